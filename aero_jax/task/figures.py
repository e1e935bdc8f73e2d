"""The evaluation trace figure (the paper's Fig. 3), drawn for a sweep, a classical controller
and a device run alike; matplotlib is imported when it is drawn, never at import."""

from __future__ import annotations

import numpy as np

from aero_jax.store.files import atomic_save_figure, pyplot


def plot_trace(trace, path, title: str = "", dt: float = 0.1) -> None:
    """Fig. 3: target and pitch [deg] (top) and voltage [V] (bottom) over the 80 s profile.

    ``trace``: anything with ``theta``, ``target`` and ``voltage`` ``[800]`` (an
    :class:`aero_jax.task.evaluation.EvalTrace`, a device evaluation). ``theta[t]`` is the pitch
    after step t, at (t + 1) dt; ``target[t]`` is held during step t. NaN (a device run's steps
    after a crash) is left blank. The one trace figure of the sweep report, the LQI reference
    and the hardware runs.
    """
    plt = pyplot()
    theta = np.asarray(trace.theta)
    t = (np.arange(theta.shape[-1]) + 1) * dt
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    a1.step(t, np.rad2deg(np.asarray(trace.target)), "k--", where="pre", lw=1.2, label="target")
    a1.plot(t, np.rad2deg(theta), "C0", lw=1.5, label="pitch")
    a1.set_ylabel("angle [°]")
    a1.legend(loc="upper right")
    a1.grid(alpha=0.3)
    if title:
        a1.set_title(title, fontsize=10)
    a2.plot(t, np.asarray(trace.voltage), "C3", lw=1)
    a2.set_ylabel("voltage [V]")
    a2.set_xlabel("time [s]")
    a2.grid(alpha=0.3)
    fig.tight_layout()
    atomic_save_figure(fig, path)
