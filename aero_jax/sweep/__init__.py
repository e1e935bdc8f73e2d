"""The study: a TOML sweep resolved once (:mod:`.spec`), every arm x seed trained in one compiled
program in resumable, checkpointed chunks (:mod:`.runner`, :mod:`.parallel`), its live logs
(:mod:`.live_log`), outputs (:mod:`.outputs`) and tables (:mod:`.report`), driven by
``python -m aero_jax.sweep`` (:mod:`.cli`); around a study: :mod:`.peek` (the evaluations so far),
:mod:`.compare` (two runs side by side), :mod:`.agreement` (the paper's Table 2 pattern against
ours), :mod:`.rerender` (the tables again from the files), :mod:`.upgrade` (older outputs in
today's format), :mod:`.paper` (the paper's Table 2 beside ours)."""
