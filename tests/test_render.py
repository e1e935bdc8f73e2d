"""What the figures say they show (#35 item 3), and the gymnasium adapter's drawing (item 6)."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture
def saved_figures(monkeypatch):
    """The figures a plotting function saves, kept open instead of written."""
    from aero_jax.sweep import report

    figs = []
    monkeypatch.setattr(report, "atomic_save_figure", lambda fig, path: figs.append(fig))
    return figs


@pytest.mark.parametrize("seeds, words", [(3, "over 3 seeds"), (1, "over 1 seed")])
def test_the_curves_say_they_are_in_training_evaluations_over_n_seeds(saved_figures, seeds, words):
    from aero_jax.sweep import report

    dev = np.random.default_rng(0).uniform(1, 10, (2, seeds, 4))
    report.plot_deviation_curves(np.arange(1, 5) * 2048, dev, ["baseline", "new_setting"], ["B", "N"], seeds, "x")
    titles = [ax.get_title() for ax in saved_figures[0].axes]
    assert len(titles) == 2 and all("in-training evaluations, mean ± std " + words in t for t in titles), titles
    assert all(not t.endswith("s") or words.endswith("s") for t in titles)


def test_peek_says_its_table_holds_in_training_evaluations():
    from aero_jax.analysis import peek

    dev = np.full((1, 2, 1), 3.0)
    text = peek.table_markdown(["a"], 2, np.array([2048]), dev, dev)
    assert "In-training evaluations" in text and "not the final policy" in text and "all its 2 seeds" in text
