"""From logs to an identified plant: read, window, split, fit, judge, report.

:func:`identify` is what ``python -m aero_jax.identify`` runs; it returns the report (a dict,
also written as the ``[identification]`` table of the plant file).
"""

from __future__ import annotations

import math

import numpy as np

from aero_jax.identify import fit as F
from aero_jax.identify import logs as L
from aero_jax.identify import model as M
from aero_jax.task import env as env_lib

DEFAULT_LATENCY_GUESS = 0.02
"""Start value of a fitted latency [s] (the twin's default)."""


def _load_windows(paths, base, options: F.FitOptions):
    """``(windows, log_datas)`` of all the logs named by ``paths`` (``LogError`` on a bad one)."""
    dt = float(base.dt)
    length = int(round(options.window_s / dt))
    lead = int(round(options.lead_s / dt))
    datas, parts = [], []
    for arg in paths:
        for f in L.log_files(arg):
            d = L.read_log(f, dt=dt, min_periods=lead + length + L.SG_HALF + 1)
            w = L.make_windows(d.stretches, length, lead, dt, float(base.end_stop))
            if w.n == 0:
                raise L.LogError(f"{f}: no window of {options.window_s:g} s clear of the end stop")
            datas.append(d)
            parts.append(w)
    w = parts[0]
    for p in parts[1:]:
        w = L.Windows(
            np.concatenate([w.u, p.u]),
            np.concatenate([w.y, p.y]),
            np.concatenate([w.theta_lead, p.theta_lead]),
            np.concatenate([w.rate, p.rate]),
            w.source + p.source,
            np.concatenate([w.row, p.row]),
            lead,
            length,
        )
    return w, datas


def split(w: L.Windows, every: int):
    """``(train, held_out)``: every ``every``-th window held out (interleaved in time, so both
    sets cover every operating point)."""
    idx = np.arange(w.n)
    held = idx % every == every - 1
    return w.take(idx[~held]), w.take(idx[held])


def _thin_and_split(w: L.Windows, datas, options: F.FitOptions):
    """``(train, held_out)`` of ``w`` thinned evenly to ``options.max_windows`` (the fit's cost is
    linear in the windows); ``LogError`` if too few remain to fit."""
    if w.n > options.max_windows:
        w = w.take(np.linspace(0, w.n - 1, options.max_windows).round().astype(int))
    train, held = split(w, options.holdout_every)
    if train.n < 4:
        raise L.LogError(
            f"{', '.join(str(d.path) for d in datas)}: too short: {w.n} windows of "
            f"{options.window_s:g} s; the fit needs at least 6"
        )
    return train, held


def _resolve_latency(datas, fields, latency):
    """``(fields, latency guess [s], source)``: the logged latency unless given or fitted; fitted
    (``latency`` added to ``fields``) where the logs do not record one."""
    fields = list(fields)
    if latency is not None:
        return [f for f in fields if f != M.LATENCY], float(latency), "--latency"
    known = {d.latency_s for d in datas}
    if M.LATENCY in fields:
        guess = next((v for v in known if v is not None), DEFAULT_LATENCY_GUESS)
        return fields, guess, "fitted"
    if None in known:
        return (
            fields + [M.LATENCY],
            DEFAULT_LATENCY_GUESS,
            "fitted (not recorded in " + ", ".join(str(d.path) for d in datas if d.latency_s is None) + ")",
        )
    if len(known) > 1:
        raise L.LogError(
            f"the logs were recorded with different latencies {sorted(known)}; identify them apart or pass --latency"
        )
    return fields, float(known.pop()), datas[0].latency_source


def identify(paths, fields=F.DEFAULT_FIT, base=None, options: F.FitOptions | None = None, latency=None) -> dict:
    """Identify ``fields`` of ``base`` (default: the nominal plant) from the logs ``paths``.

    Returns ``{"plant": {field: value}, "identification": {...}, "_windows": (train, held),
    "_models": {...}}``; the keys starting with ``_`` are for the plots, not the file."""
    options = F.FitOptions() if options is None else options
    base = base or env_lib.make_params("baseline").plant
    for name in fields:
        M.field_spec(name, base)  # ValueError naming the valid fields
    w, datas = _load_windows(paths, base, options)
    train, held = _thin_and_split(w, datas, options)
    fields, lat, lat_source = _resolve_latency(datas, fields, latency)
    model, result, first, fixed = F.fit_identifiable(base, fields, lat, train, options)
    values = result.values() if result is not None else {}
    stds = result.stds() if result is not None else {}
    fitted_latency = values.pop(M.LATENCY, None)
    lat_std = stds.pop(M.LATENCY, None)
    nominal = M.Model(
        base=base.replace(substeps=options.substeps),
        specs=(),
        latency=float(lat if fitted_latency is None else fitted_latency),
    )
    z = result.z if result is not None else np.zeros(0)
    err = {
        "heldout": F.errors_deg(model, z, held),
        "train": F.errors_deg(model, z, train),
        "heldout_nominal": F.errors_deg(nominal, np.zeros(0), held),
    }
    weak = F.weak_directions(first, options.rel_std_limit) if first is not None and len(first.specs) else []
    ident = {
        "data": [str(d.path) for d in datas],
        "fitted": list(values),
        "not_identifiable": [f["field"] for f in fixed],
        "not_identifiable_note": "left at the nominal value: relative std above "
        f"{options.rel_std_limit:g} in the fit with all requested fields",
        "nominal": {k: float(getattr(base, k)) for k in values}
        | {f["field"]: float(getattr(base, f["field"])) for f in fixed if f["field"] != M.LATENCY},
        "std": stds,
        "relative_std": {k: stds[k] / abs(v) if v else math.inf for k, v in values.items()},
        "latency_s": float(lat if fitted_latency is None else fitted_latency),
        "latency_source": lat_source,
        "windows_train": int(train.n),
        "windows_heldout": int(held.n),
        "window_s": options.window_s,
        "lead_s": options.lead_s,
        "residual_rms_counts": math.sqrt(result.s2) if result is not None else math.nan,
        "error_deg": {
            "heldout_free_run_rms": err["heldout"]["free_run_rms_deg"],
            "heldout_one_step_rms": err["heldout"]["one_step_rms_deg"],
            "heldout_free_run_rms_nominal": err["heldout_nominal"]["free_run_rms_deg"],
            "heldout_one_step_rms_nominal": err["heldout_nominal"]["one_step_rms_deg"],
            "train_free_run_rms": err["train"]["free_run_rms_deg"],
        },
        "weak_directions": [
            " ".join(f"{c:+.2f} {n}" for n, c in d["direction"].items()) + f" (std {d['std']:.3g})" for d in weak
        ],
        "method": "multiple shooting over windows, optax.adam then Levenberg-Marquardt; std from the "
        "Gauss-Newton curvature with per-window initial states marginalised",
    }
    if fitted_latency is not None:
        ident["std"]["latency_s"] = lat_std
    return {
        "plant": values,
        "identification": ident,
        "_windows": (train, held),
        "_models": {"identified": (model, z), "nominal": (nominal, np.zeros(0))},
    }
