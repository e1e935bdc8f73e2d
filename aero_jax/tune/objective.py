"""The objectives of a search, per run, from a finished sweep's ``metrics.npz``.

One reader for a batch just trained and for one finished before an interruption, so a resumed
search tells Optuna exactly what an uninterrupted one would. The numbers are those of the sweep's
report: ``final_deviation`` is Table 2's deviation (the last evaluation, :func:`report.arm_stats`),
``steps_to_4`` its steps to 4 deg (:func:`ppo.steps_to_threshold`) with a failure counted as the
steps per run + 1, ``auc`` the mean over the evaluation curve, ``voltage`` Table 2's voltage (the
mean |V| of the last evaluation), ``robust_deviation`` the median over the declared plants of
the final policy's deviation (:mod:`.robust`, when the program's ``robust.npz`` is there),
``generalization`` the final policy's mean deviation over the random profiles (the report's
random-profiles column).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from aero_jax.learner import ppo
from aero_jax.task.evaluation import THRESHOLD_DEG


def run_values(out, robust_plants=()) -> tuple[list[str], dict[str, np.ndarray]]:
    """``(arms, {objective: [arms, seeds]})`` of the finished sweep in ``out``, with
    ``success`` (reached 4 deg) beside the objectives; ``robust_deviation`` with
    ``robust_plants`` (from ``robust.npz``: NaN when it is not there)."""
    from aero_jax.tune import robust

    out = Path(out)
    steps_per_run = int(json.loads((out / "manifest.json").read_text())["steps_per_run"])
    with np.load(out / "metrics.npz") as z:
        arms = [str(a) for a in z["arms"]]
        dev = np.asarray(z["deviation"], np.float64)  # [arms, seeds, evaluations]
        steps = np.asarray(z["eval_steps"])
        volt = np.asarray(z["voltage"], np.float64) if "voltage" in z.files else np.full(dev.shape, np.nan)
        gen = (
            np.asarray(z["generalization"], np.float64).mean(axis=-1)  # [arms, seeds, profiles]
            if "generalization" in z.files
            else np.full(dev.shape[:2], np.nan)
        )
    reach = ppo.steps_to_threshold(np.broadcast_to(steps, dev.shape), dev, THRESHOLD_DEG)
    values = {
        "final_deviation": dev[..., -1],
        "voltage": volt[..., -1],
        "steps_to_4": np.where(reach >= 0, reach, steps_per_run + 1).astype(np.float64),
        "auc": dev.mean(axis=-1),
        "generalization": gen,
        "success": (reach >= 0).astype(np.float64),
    }
    if robust_plants:
        found = robust.read(out, robust_plants)
        if found is None:
            values["robust_deviation"] = np.full(dev.shape[:2], np.nan)
        else:
            names, rdev = found
            values["robust_deviation"] = np.median(rdev, axis=0)[[names.index(a) for a in arms]]
    return arms, values


def trial_value(per_seed) -> float:
    """A trial's objective: the mean over its seeds; NaN when a seed's is not finite (a diverged
    run), which the search tells Optuna as a failed trial."""
    per_seed = np.asarray(per_seed, np.float64)
    return float(per_seed.mean()) if np.isfinite(per_seed).all() else math.nan
