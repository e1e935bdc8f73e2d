"""The learner: SB3-faithful PPO (:mod:`.ppo`), its networks and the epoch permutations.
Imports only :mod:`aero_jax.task` and the configuration layer."""
