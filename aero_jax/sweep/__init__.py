"""The study: a TOML sweep (:mod:`.spec`) of arms x seeds trained in one compiled program
(:mod:`.runner`, :mod:`.parallel`), checkpointed (:mod:`.checkpoint`), reported
(:mod:`.report`) and driven by ``python -m aero_jax.sweep`` (:mod:`.cli`)."""
