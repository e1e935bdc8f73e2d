"""Figures of a hardware run: the evaluation trace (the paper's Fig. 3) and the learning curve
(the paper's Fig. 2 for one run).

The trace figure is the sweep's (:func:`aero_jax.task.figures.plot_trace`), the paper's
real-system row is :data:`aero_jax.task.paper.REAL_SYSTEM`; matplotlib is imported when a
figure is drawn, never at import.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from aero_jax.store.files import atomic_save_figure, pyplot
from aero_jax.task import figures, paper
from aero_jax.task.evaluation import THRESHOLD_DEG


def plot_trace(path, theta, target, voltage, dt: float = 0.1, title: str = "") -> None:
    """:func:`aero_jax.task.figures.plot_trace` of the arrays ``[800]`` of a device evaluation."""
    figures.plot_trace(SimpleNamespace(theta=theta, target=target, voltage=voltage), path, title, dt=dt)


def plot_learning_curve(path, history: list[dict], label: str, show_paper: bool = True) -> None:
    """Mean deviation on the profile [deg] against training steps, device and model.

    The x axis spans the run's own steps (0 to the last update's, or the last evaluation's if
    later); the paper's real-system result (:data:`aero_jax.task.paper.REAL_SYSTEM`, 4 deg after
    200k steps) is drawn as a marker only where it falls inside, else named in the legend."""
    plt = pyplot()
    evals = [h for h in history if h.get("eval_step", -1) >= 0]
    fig, ax = plt.subplots(figsize=(7, 4))
    span = max([int(h.get("steps", 0)) for h in history] + [int(h["eval_step"]) for h in evals] + [1])
    if evals:
        steps = np.array([h["eval_step"] for h in evals])
        ax.plot(steps, [h["eval_deviation"] for h in evals], "o-", ms=3, label=f"{label}: device eval")
        if all("model_deviation" in h for h in evals):
            ax.plot(
                steps,
                [h["model_deviation"] for h in evals],
                "--",
                color="gray",
                lw=1,
                label="same policy on the JAX model",
            )
    ax.axhline(THRESHOLD_DEG, color="k", lw=0.8, ls=":", label=f"{THRESHOLD_DEG:g} deg")
    if show_paper:
        real = paper.REAL_SYSTEM
        text = f"paper, real system ({real['steps_to_4'] / 1000:.0f}k steps, {real['deviation']:.2f} deg)"
        if real["steps_to_4"] <= span:
            ax.plot([real["steps_to_4"]], [real["deviation"]], "r*", ms=10, label=text)
        else:  # beyond this run: a legend entry without a marker, the curve keeps the axis
            ax.plot([], [], " ", label=text + ": beyond this run")
    ax.set_xlim(0, span * 1.02)
    ax.set_xlabel("training steps")
    ax.set_ylabel("mean deviation on the profile [deg]")
    ax.set_yscale("log")
    # Here, not at the top: matplotlib is loaded only when a figure is drawn (pyplot() above).
    from matplotlib.ticker import FixedLocator, FormatStrFormatter, FuncFormatter, NullFormatter

    ax.yaxis.set_major_locator(FixedLocator([1, 2, 3, 4, 5, 7, 10, 20, 30, 50, 100, 150]))
    ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k" if x else "0"))
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_save_figure(fig, path)
