"""Issue 23: a hardware run's learning curve spans the run's own steps; the paper's real-system
marker (200k steps) is drawn only where it falls inside, else named in the legend."""

from __future__ import annotations

import pytest

from aero_jax.hardware import plots
from aero_jax.task import paper


def _history(steps: int, n_steps: int = 2048, eval_freq: int = 10_000) -> list[dict]:
    """A run's history: one entry per rollout, an evaluation where EvalCallback's step falls."""
    history = []
    for it in range(-(-steps // n_steps)):
        after = (it + 1) * n_steps
        eval_step = (after // eval_freq) * eval_freq
        h = {"iteration": it, "steps": after, "eval_step": -1}
        if eval_step > it * n_steps:
            h.update(
                eval_step=eval_step,
                eval_deviation=10.0 / (1 + after / 20_000),
                model_deviation=9.0 / (1 + after / 20_000),
            )
        history.append(h)
    return history


@pytest.fixture()
def drawn(monkeypatch, tmp_path):
    """``draw(history) -> axes`` of the learning curve, saved to a PNG as the run does."""
    figs = []
    real = plots.atomic_save_figure
    monkeypatch.setattr(plots, "atomic_save_figure", lambda fig, path: (figs.append(fig), real(fig, path)))

    def draw(history):
        plots.plot_learning_curve(tmp_path / "learning_curve.png", history, "twin")
        assert (tmp_path / "learning_curve.png").stat().st_size > 10_000
        return figs[-1].axes[0]

    return draw


def _drawn_x(ax) -> list[float]:
    return [float(x) for line in ax.get_lines() for x in line.get_xdata()]


def test_a_short_run_spans_its_own_steps(drawn):
    ax = drawn(_history(20_000))
    lo, hi = ax.get_xlim()
    assert lo == 0 and 20_480 <= hi <= 22_000
    assert paper.REAL_SYSTEM["steps_to_4"] not in _drawn_x(ax)  # beyond the run: no marker
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("paper, real system" in t and "beyond this run" in t for t in legend), legend


def test_a_run_past_the_papers_steps_shows_its_marker(drawn):
    ax = drawn(_history(250_000))
    assert 250_000 <= ax.get_xlim()[1] <= 262_000
    assert paper.REAL_SYSTEM["steps_to_4"] in _drawn_x(ax)
    assert not any("beyond this run" in t.get_text() for t in ax.get_legend().get_texts())
