"""The readers of a finished (or running) study: everything that reads a sweep's files and
computes nothing that trains. :mod:`.peek` (the evaluations so far of a running study),
:mod:`.compare` (two runs of the same arms side by side), :mod:`.agreement` (the paper's Table 2
pattern against ours), :mod:`.rerender` (the tables again from the files), :mod:`.upgrade`
(older outputs in today's format), :mod:`.paper` (the paper's Table 2 beside ours),
:mod:`.budget` (a search front's rerun per voltage budget), :mod:`.startup` (a search's random
start-up as a designed experiment), and the robustness map (:mod:`.robustness_map` computes it,
:mod:`.robustness_grid` holds its data, :mod:`.robustness_render` draws it); :mod:`.report_cli`
ends a reader's command line. The engine that runs a study is :mod:`aero_jax.sweep`."""
