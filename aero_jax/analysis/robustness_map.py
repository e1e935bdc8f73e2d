"""``python -m aero_jax.analysis.robustness_map DIR``: every final policy of a study on a grid of plants.

    python -m aero_jax.analysis.robustness_map results/reference/randomization
    python -m aero_jax.analysis.robustness_map DIR --grid thrust_scale=0.6:1.4:9 --grid dead_zone=0:2:9
    python -m aero_jax.analysis.robustness_map DIR --grid "Dp*=0.5:2:7"     # a factor of each arm's nominal

A grid axis is ``FIELD=LO:HI:N`` (``N`` values from ``LO`` to ``HI`` in the field's unit) or
``FIELD*=LO:HI:N`` (multiples of each arm's nominal value); one or two axes, fields of
:data:`aero_jax.task.randomization.RANDOMIZABLE`. Every policy (arm x seed) runs on every plant
of the grid and on its arm's nominal plant, on the paper's 80 s profile and on the study's
seeded random profiles, in one compiled program (a ``lax.map`` over the plants of a ``vmap``
over arms, seeds and profiles, so the memory is that of one plant's evaluations). Each arm keeps
its own scaling and nominal plant; only the grid's fields change.

Writes to ``DIR/robustness_map/`` (or ``--out``): ``robustness_map.npz`` (every number),
``ARM.png`` per arm (the median deviation over seeds per plant on the profile and on the random
profiles, and the fraction of seeds under 4 deg, with the nominal plant and the arm's training
ranges marked), ``table.md`` and ``table.csv`` (per arm: the nominal figures, the median and the
worst case over the grid) and ``manifest.json``; ``robustness_map MAPDIR --rerender`` writes the
tables and figures again from those files. Exit status 2 with one line for a bad grid or a directory that
is not a finished study.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from aero_jax.analysis import robustness_render as render
from aero_jax.analysis.robustness_grid import Axis, MapResult
from aero_jax.config import ConfigError, check_value
from aero_jax.learner import policy_files, ppo
from aero_jax.store import provenance
from aero_jax.sweep.runner import N_GENERALIZATION_PROFILES, generalization_profiles
from aero_jax.task import env as env_lib
from aero_jax.task import evaluation
from aero_jax.task.plant import Aero2Params
from aero_jax.task.randomization import RANDOMIZABLE

DEFAULT_GRID = ("thrust_scale=0.6:1.4:9", "dead_zone=0:2:9")
DEFAULT_SUBDIR = "robustness_map"
MAX_POINTS = 101
"""Values per axis at most (a 101 x 101 map is 10,201 plants per policy)."""
_AXIS = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(\*?)=\s*([^:]+):([^:]+):([^:]+)\s*$")


def parse_axis(text: str) -> Axis:
    """``FIELD=LO:HI:N`` or ``FIELD*=LO:HI:N``; :class:`ConfigError` naming ``--grid``."""
    m = _AXIS.match(text)
    if not m:
        raise ConfigError(f"--grid {text!r}: expected FIELD=LO:HI:N (or FIELD*=LO:HI:N for multiples of the "
                          f"nominal value), e.g. thrust_scale=0.6:1.4:9")
    field, star, lo, hi, n = m.groups()
    if field not in RANDOMIZABLE:
        raise ConfigError(f"--grid {text!r}: unknown plant field {field!r}; valid fields: {', '.join(RANDOMIZABLE)}")
    try:
        lo, hi, n_f = float(lo), float(hi), float(n)
    except ValueError:
        raise ConfigError(f"--grid {text!r}: LO, HI and N must be numbers") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise ConfigError(f"--grid {text!r}: LO and HI must be finite with LO <= HI")
    if n_f != int(n_f) or not 1 <= n_f <= MAX_POINTS:
        raise ConfigError(f"--grid {text!r}: N = {n} must be an integer from 1 to {MAX_POINTS}")
    return Axis(field, np.linspace(lo, hi, int(n_f)), bool(star))


def check_axes(axes: list[Axis], nominals: dict[str, Aero2Params]) -> None:
    """Two axes at most, distinct fields, and every plant of the grid valid for every arm
    (the field's declared range), before anything compiles."""
    if not 1 <= len(axes) <= 2:
        raise ConfigError(f"--grid: give one or two axes, got {len(axes)}")
    if len({a.field for a in axes}) != len(axes):
        raise ConfigError(f"--grid: the axes set the same field twice ({', '.join(a.field for a in axes)})")
    for a in axes:
        for arm, plant in nominals.items():
            base = float(getattr(plant, a.field)) if a.factor else 1.0
            for v in (a.values[0] * base, a.values[-1] * base):
                check_value(Aero2Params, a.field, float(v), f"--grid {a.field} (arm {arm})")


def grid_points(axes: list[Axis]) -> np.ndarray:
    """``[1 + G, K]``: row 0 is NaN (each arm's nominal plant), then the grid, the last axis
    fastest (``G = N_1 N_2``)."""
    mesh = np.meshgrid(*[a.values for a in axes], indexing="ij")
    grid = np.stack([m.ravel() for m in mesh], axis=-1)
    return np.concatenate([np.full((1, len(axes)), np.nan), grid]).astype(np.float32)


def make_map_fn(axes: list[Axis], n_profiles: int):
    """``jit`` of ``(eval env params [A], policy params [A, S, ...], points [P, K]) ->
    (deviation, voltage, crashed [P, A, S], random-profile deviation [P, A, S, n_profiles])``.
    A NaN coordinate keeps the arm's nominal value of that field."""
    fields, factors = tuple(a.field for a in axes), tuple(a.factor for a in axes)
    profiles = generalization_profiles(n_profiles)

    def one(env_params, params, point):
        nominal = env_params.plant
        new = {}
        for k, (field, factor) in enumerate(zip(fields, factors)):
            base = jnp.asarray(getattr(nominal, field), jnp.float32)
            value = point[k] * base if factor else point[k]
            new[field] = jnp.where(jnp.isnan(point[k]), base, value)
        ep = env_params.replace(plant=nominal.replace(**new))
        policy = ppo.deterministic_policy(params)
        m = evaluation.evaluate(policy, ep)[0]

        def on_profile(profile):
            p = ep.replace(formulation=ep.formulation.replace(profile=profile))
            return evaluation.evaluate(policy, p)[0].deviation_deg

        return m.deviation_deg, m.voltage, m.crashed, jax.vmap(on_profile)(profiles)

    per_arm = jax.vmap(jax.vmap(one, in_axes=(None, 0, None)), in_axes=(0, 0, None))
    return jax.jit(lambda env_params, params, points: jax.lax.map(lambda p: per_arm(env_params, params, p), points))


def compute(study: Path, axes: list[Axis], n_profiles: int = N_GENERALIZATION_PROFILES,
            arms: list[str] | None = None) -> MapResult:
    """Evaluate the final policies of the finished study in ``study`` on the grid."""
    params, index = policy_files.load_all_policies(study)
    names = list(index["arms"])
    if arms is not None:
        unknown = [a for a in arms if a not in names]
        if unknown:
            raise ConfigError(f"--arms: unknown arm(s) {', '.join(unknown)}; valid arms: {', '.join(names)}")
        keep = [names.index(a) for a in arms]
        params = jax.tree.map(lambda x: x[np.asarray(keep)], params)
        names = list(arms)
    where = study / policy_files.POLICIES_INDEX
    train = {a: policy_files.arm_train_params(index, a, where) for a in names}
    check_axes(axes, {a: p.plant for a, p in train.items()})
    env_params = env_lib.stack([evaluation.eval_params(train[a]) for a in names])
    points = grid_points(axes)
    t0 = time.time()
    dev, volt, crashed, gen = jax.device_get(make_map_fn(axes, n_profiles)(env_params, params, points))
    wall = time.time() - t0
    shape = tuple(len(a.values) for a in axes)

    def grid(x):  # [1 + G, A, S, ...] -> [A, S, N_1, (N_2)]
        x = np.moveaxis(np.asarray(x[1:]), 0, 2)
        return x.reshape(*x.shape[:2], *shape, *x.shape[3:])

    ranges = {a: _ranges_in_grid(train[a], axes) for a in names if train[a].randomization is not None}
    return MapResult(arms=names, seeds=int(index["seeds"]), axes=axes, deviation=grid(dev), voltage=grid(volt),
                     crashed=grid(crashed), random_deviation=grid(gen).mean(axis=-1),
                     nominal_deviation=np.asarray(dev[0]), nominal_voltage=np.asarray(volt[0]),
                     nominal_random_deviation=np.asarray(gen[0]).mean(axis=-1), ranges=ranges,
                     nominal_point=np.asarray([[1.0 if x.factor else float(getattr(train[a].plant, x.field))
                                                for x in axes] for a in names]), wall_s=wall)


def _ranges_in_grid(params, axes: list[Axis]) -> dict:
    """An arm's training ranges ``{field: [low, high]}``: on a factor axis as multiples of its
    nominal, else in the field's unit."""
    factor = {a.field for a in axes if a.factor}
    out = {}
    for field, r in params.randomization.table().items():
        base = float(getattr(params.plant, field)) if field in factor else 1.0
        out[field] = [r["low"] / base, r["high"] / base]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.analysis.robustness_map",
                                description="every final policy of a finished study on a grid of plants")
    p.add_argument("study", type=Path, help="a finished sweep's output directory (holding policies.json)")
    p.add_argument("--grid", action="append", metavar="FIELD=LO:HI:N",
                   help=f"a grid axis, repeatable (one or two; FIELD*=LO:HI:N: multiples of the nominal); "
                        f"default {' '.join(DEFAULT_GRID)}")
    p.add_argument("--random-profiles", type=int, default=N_GENERALIZATION_PROFILES,
                   help="seeded random 80 s profiles per plant (the study's generalization set)")
    p.add_argument("--arms", help="comma-separated subset of the study's arms")
    p.add_argument("--out", type=Path, help=f"output directory (default STUDY/{DEFAULT_SUBDIR})")
    p.add_argument("--rerender", action="store_true",
                   help="STUDY is a map's directory: write its tables and figures again from its files")
    args = p.parse_args(argv)

    if args.rerender:
        try:
            render.write_views(render.load(args.study), args.study)
        except ValueError as err:
            print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
            return 2
        return 0
    try:
        if not (args.study / "manifest.json").is_file():
            raise ConfigError(f"{args.study}: no manifest.json: not a finished study (its manifest is written last)")
        if not 1 <= args.random_profiles <= 1000:
            raise ConfigError(f"--random-profiles {args.random_profiles}: must be from 1 to 1000")
        axes = [parse_axis(t) for t in (args.grid or DEFAULT_GRID)]
        arms = args.arms.split(",") if args.arms else None
        print(f"[robustness_map] {args.study}: {' x '.join(f'{a.field} {len(a.values)}' for a in axes)} plants, "
              f"the profile and {args.random_profiles} random profiles; compiling ...", file=sys.stderr, flush=True)
        result = compute(args.study, axes, args.random_profiles, arms)
    except (ConfigError, FileNotFoundError, ValueError) as err:
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    out = args.out or args.study / DEFAULT_SUBDIR
    out.mkdir(parents=True, exist_ok=True)
    render.write(result, out, args.study, argv if argv is not None else sys.argv[1:],
                 provenance.record())
    plants = math.prod(len(a.values) for a in axes)
    print(f"[robustness_map] {len(result.arms)} arms x {result.seeds} seeds x {plants} plants in "
          f"{result.wall_s:.0f} s (compile included) -> {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
