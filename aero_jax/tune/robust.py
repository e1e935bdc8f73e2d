"""``robust_deviation``: every final policy of a batch program on a declared set of plants.

After a program of a batch has trained, each of its policies (arm x seed) runs on the 80 s
profile on every plant of ``[search] robust_plants`` (each the arm's nominal evaluation plant
with the declared fields replaced), in one compiled program as the robustness map evaluates its
grid: a ``lax.map`` over the plants of a ``vmap`` over arms and seeds. The deviations go to the
program's ``robust.npz`` (``deviation [plants, arms, seeds]`` in deg), atomically, so that a
resumed search reads what an uninterrupted one computed. The objective of a run is the median
over the plants; of a trial, its mean over seeds (:mod:`.objective`).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from aero_jax.learner import policy_files, ppo
from aero_jax.store import files
from aero_jax.task import env as env_lib
from aero_jax.task import evaluation

ROBUST_FILE = "robust.npz"


def _plant_points(plants) -> tuple[tuple[str, ...], np.ndarray]:
    """``(fields, points [P, K])``: the union of the plants' fields (sorted) and each plant's
    values, NaN where a plant keeps the arm's nominal value of a field."""
    fields = tuple(sorted({k for p in plants for k in p}))
    points = np.array([[float(p.get(f, np.nan)) for f in fields] for p in plants], np.float32)
    return fields, points


def _map_fn(fields: tuple[str, ...]):
    """``jit`` of ``(eval env params [A], policy params [A, S, ...], points [P, K]) -> deviation
    [P, A, S]`` (deg, the 80 s profile)."""

    def one(env_params, params, point):
        nominal = env_params.plant
        new = {
            f: jnp.where(jnp.isnan(point[k]), jnp.asarray(getattr(nominal, f), jnp.float32), point[k])
            for k, f in enumerate(fields)
        }
        ep = env_params.replace(plant=nominal.replace(**new))
        return evaluation.evaluate(ppo.deterministic_policy(params), ep)[0].deviation_deg

    per_arm = jax.vmap(jax.vmap(one, in_axes=(None, 0, None)), in_axes=(0, 0, None))
    return jax.jit(lambda env_params, params, points: jax.lax.map(lambda p: per_arm(env_params, params, p), points))


def evaluate(out: Path, plants) -> np.ndarray:
    """Evaluate the finished program in ``out`` on ``plants`` and write ``out/robust.npz``;
    the deviations ``[P, A, S]`` [deg]."""
    out = Path(out)
    params, index = policy_files.load_all_policies(out)
    names = list(index["arms"])
    where = out / policy_files.POLICIES_INDEX
    env_params = env_lib.stack([evaluation.eval_params(policy_files.arm_train_params(index, a, where)) for a in names])
    fields, points = _plant_points(plants)
    dev = np.asarray(jax.device_get(_map_fn(fields)(env_params, params, points)), np.float64)
    files.atomic_savez(
        out / ROBUST_FILE, arms=np.asarray(names), fields=np.asarray(fields), points=points, deviation=dev
    )
    return dev


def read(out: Path, plants) -> tuple[list[str], np.ndarray] | None:
    """``(arms, deviation [P, A, S])`` of ``out/robust.npz``, or None when it is missing or was
    computed on other plants (then :func:`evaluate` computes it again)."""
    path = Path(out) / ROBUST_FILE
    if not path.is_file():
        return None
    fields, points = _plant_points(plants)
    with np.load(path) as z:
        same = (
            tuple(str(f) for f in z["fields"]) == fields
            and z["points"].shape == points.shape
            and np.array_equal(z["points"], points, equal_nan=True)
        )
        return ([str(a) for a in z["arms"]], np.asarray(z["deviation"], np.float64)) if same else None
