"""The engine that runs a study: a TOML sweep resolved once (:mod:`.spec`), every arm x seed
trained in one compiled program in resumable, checkpointed chunks (:mod:`.runner`,
:mod:`.parallel`), the output lock (:mod:`.lock`), its live logs (:mod:`.live_log`), outputs
(:mod:`.outputs`) and tables (:mod:`.report`), driven by ``python -m aero_jax.sweep``
(:mod:`.cli`). The readers of a finished study live in :mod:`aero_jax.analysis`; their old paths
here (``aero_jax.sweep.peek`` and the rest) are shims for one release (:mod:`._moved`)."""
