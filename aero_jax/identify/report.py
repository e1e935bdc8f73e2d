"""Outputs of an identification: the plant file (TOML) and the fit plot.

The file's ``[plant]`` table holds the fitted Aero2Params fields only (the fields not
identifiable are left out, so the nominal values apply), readable by
:func:`aero_jax.config.read_plant_file` and ``env.make_params(plant_file=...)``; the
``[identification]`` table is metadata (uncertainty, data, errors) that they ignore.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aero_jax.config import toml_value
from aero_jax.identify import fit as F
from aero_jax.store.files import atomic_save_figure, atomic_write_text, pyplot


def _table(name: str, table: dict, lines: list) -> None:
    lines.append(f"[{name}]")
    subs = {}
    for k, v in table.items():
        if isinstance(v, dict):
            subs[k] = v
        else:
            lines.append(f"{k} = {toml_value(v)}")
    lines.append("")
    for k, v in subs.items():
        _table(f"{name}.{k}", v, lines)


def _plant_toml(report: dict, command: str = "") -> str:
    """The plant file's text (``[plant]`` and ``[identification]``)."""
    lines = ["# Identified Aero 2 plant: python -m aero_jax.identify", f"# {command}".rstrip(), ""]
    _table("plant", report["plant"], lines)
    _table("identification", report["identification"], lines)
    return "\n".join(lines)


def write_plant_toml(path, report: dict, command: str = "") -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, _plant_toml(report, command))


def plot_fit(path, report: dict, n_windows: int = 8, title: str = "") -> None:
    """Measured against simulated pitch (identified and nominal model, free run from each
    window's start) and the applied voltage, for ``n_windows`` held-out windows in a row."""
    _, held = report["_windows"]
    if held.n == 0:
        return
    idx = np.linspace(0, held.n - 1, min(n_windows, held.n)).round().astype(int)
    w = held.take(np.unique(idx))
    sims = {k: F.predictions(m, z, w)[0] for k, (m, z) in report["_models"].items()}
    W = w.length
    dt = 0.1
    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(11, 6), sharex=True, height_ratios=(2, 1))
    for i in range(w.n):
        t = (i * (W + 2) + np.arange(W + 1)) * dt
        ax1.plot(t, np.degrees(w.y[i]), ".", color="k", ms=3, label="measured" if i == 0 else None)
        ax1.plot(t, np.degrees(sims["identified"][i]), "-", color="C0", label="identified" if i == 0 else None)
        ax1.plot(t, np.degrees(sims["nominal"][i]), "--", color="C3", lw=1, label="nominal" if i == 0 else None)
        ax2.step(t, w.u[i, w.lead :], where="pre", color="C2")
    e = report["identification"]["error_deg"]
    ax1.set_ylabel("pitch [deg]")
    ax1.set_title(
        title
        or f"held-out windows, free run from each start: RMS {e['heldout_free_run_rms']:.2f} deg "
        f"identified, {e['heldout_free_run_rms_nominal']:.2f} deg nominal"
    )
    ax1.legend(loc="upper right", fontsize=8)
    ax2.set_ylabel("voltage [V]")
    ax2.set_xlabel(f"time [s] ({w.n} windows of {W * dt:g} s, gaps between them)")
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=110)
