"""The learner: SB3-faithful PPO (:mod:`.ppo`), its networks and the epoch permutations, and a
sweep's trained policies on disk (:mod:`.policy_files`: ``load_policy``, ``act``, ``predict``).
Imports only :mod:`aero_jax.task`, :mod:`aero_jax.store` and the configuration layer."""
