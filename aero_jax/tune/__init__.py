"""Hyperparameter search over PPO's settings for one problem formulation, with Optuna driving it
in ask/tell mode and each batch of trials x seeds trained as one compiled sweep
(``python -m aero_jax.tune SPEC.toml``; :mod:`aero_jax.tune.cli`)."""
