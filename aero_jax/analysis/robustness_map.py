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
tables and figures again from those files. Every figure is a median (or a fraction) over the arm's
``n`` seeds' final policies, and says so. A directory that holds a map already is refused unless
``--force`` (which then removes that map's files, so no figure of it stays). A grid of more than
:data:`PROGRESS_PLANTS` plants runs in :data:`PROGRESS_STEPS` slices, each followed by a
progress line with an ETA (the numbers are those of one program: each plant's evaluation is the
same). Exit status 2 with one line, before anything compiles, for a bad grid (a factor axis on a
zero nominal included), an unknown arm, an ``--out`` that cannot be written, or a directory that
is not a finished study; 1 for a failed write.
"""

from __future__ import annotations

import math
import os
import re
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from aero_jax.analysis import robustness_render as render
from aero_jax.analysis.robustness_grid import Axis, MapResult
from aero_jax.config import ConfigError, check_value, hms
from aero_jax.learner import policy_files, ppo
from aero_jax.store import provenance
from aero_jax.sweep import out_dir
from aero_jax.sweep.cli import OneLineParser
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


def _parse_axis(text: str) -> Axis:
    """``FIELD=LO:HI:N`` or ``FIELD*=LO:HI:N``; :class:`ConfigError` naming ``--grid``."""
    m = _AXIS.match(text)
    if not m:
        raise ConfigError(
            f"--grid {text!r}: expected FIELD=LO:HI:N (or FIELD*=LO:HI:N for multiples of the "
            f"nominal value), e.g. thrust_scale=0.6:1.4:9"
        )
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


def _check_axis_set(axes: list[Axis]) -> None:
    """Two axes at most, on distinct fields (nothing of the study is needed to check that)."""
    if not 1 <= len(axes) <= 2:
        raise ConfigError(f"--grid: give one or two axes, got {len(axes)}")
    if len({a.field for a in axes}) != len(axes):
        raise ConfigError(f"--grid: the axes set the same field twice ({', '.join(a.field for a in axes)})")


def _check_axes(axes: list[Axis], nominals: dict[str, Aero2Params]) -> None:
    """:func:`_check_axis_set`, and every plant of the grid valid for every arm (the field's
    declared range), and no factor axis on a field whose nominal is 0 (every multiple of 0 is
    the nominal plant again), before anything compiles."""
    _check_axis_set(axes)
    for a in axes:
        for arm, plant in nominals.items():
            base = float(getattr(plant, a.field)) if a.factor else 1.0
            if a.factor and base == 0.0:
                raise ConfigError(
                    f"--grid {a.field}*=...: arm {arm}'s nominal {a.field} is 0, so every multiple of "
                    f"it is the same plant; give the values themselves ({a.field}=LO:HI:N)"
                )
            for v in (a.values[0] * base, a.values[-1] * base):
                check_value(Aero2Params, a.field, float(v), f"--grid {a.field} (arm {arm})")


def _grid_points(axes: list[Axis]) -> np.ndarray:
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


PROGRESS_PLANTS = 64
"""Grids of more plants are evaluated in :data:`PROGRESS_STEPS` equal slices, each followed by a
progress line with an ETA (one compiled program: every slice has the same shape)."""
PROGRESS_STEPS = 20


@dataclass
class _Study:
    """A finished study's final policies, loaded and checked against the grid."""

    names: list[str]
    seeds: int
    params: dict
    train: dict


def load_study(study: Path, axes: list[Axis], arms: list[str] | None = None) -> _Study:
    """The final policies of the finished study in ``study`` (the arms ``arms``, all by
    default), with every check of the grid against them: nothing compiles here."""
    params, index = policy_files.load_all_policies(study)
    names = list(index["arms"])
    if arms is not None:
        unknown = [a for a in arms if a not in names]
        if unknown:
            raise ConfigError(f"--arms: unknown arm(s) {', '.join(unknown)}; valid arms: {', '.join(names)}")
        if len(set(arms)) != len(arms):  # the same arm twice: two rows of one arm, its figure written twice
            raise ConfigError(f"--arms {','.join(arms)}: names an arm more than once")
        keep = [names.index(a) for a in arms]
        params = jax.tree.map(lambda x: x[np.asarray(keep)], params)
        names = list(arms)
    where = study / policy_files.POLICIES_INDEX
    train = {a: policy_files.arm_train_params(index, a, where) for a in names}
    _check_axes(axes, {a: p.plant for a, p in train.items()})
    return _Study(names, int(index["seeds"]), params, train)


def evaluate(loaded: _Study, axes: list[Axis], n_profiles: int = N_GENERALIZATION_PROFILES, stream=None) -> MapResult:
    """Every policy of ``loaded`` on every plant of the grid (and its arm's nominal plant); a
    progress line with an ETA on ``stream`` (stderr) per slice of a large grid."""
    names, train = loaded.names, loaded.train
    env_params = env_lib.stack([evaluation.eval_params(train[a]) for a in names])
    points = _grid_points(axes)
    fn = make_map_fn(axes, n_profiles)
    n = len(points)
    step = n if n <= PROGRESS_PLANTS else -(-n // PROGRESS_STEPS)
    padded = np.concatenate([points, np.full((-n % step, points.shape[1]), np.nan, points.dtype)])
    t0 = time.time()
    parts, first = [], None
    for k in range(0, len(padded), step):
        parts.append(jax.device_get(fn(env_params, loaded.params, padded[k : k + step])))
        if step < n:
            done, now = min(k + step, n), time.time()
            if first is None:
                first = (now, done)  # the first slice includes the compile: the rate comes from the others
                eta = "after the next slice"
            else:
                eta = hms((n - done) * (now - first[0]) / max(done - first[1], 1))
            print(
                f"[robustness_map] plants {done}/{n} ({100 * done // n}%) | elapsed {hms(now - t0)} | ETA {eta}",
                file=stream or sys.stderr,
                flush=True,
            )
    dev, volt, crashed, gen = (np.concatenate([p[i] for p in parts])[:n] for i in range(4))
    wall = time.time() - t0
    shape = tuple(len(a.values) for a in axes)

    def grid(x):  # [1 + G, A, S, ...] -> [A, S, N_1, (N_2)]
        x = np.moveaxis(np.asarray(x[1:]), 0, 2)
        return x.reshape(*x.shape[:2], *shape, *x.shape[3:])

    ranges = {a: _ranges_in_grid(train[a], axes) for a in names if train[a].randomization is not None}
    return MapResult(
        arms=names,
        seeds=loaded.seeds,
        axes=axes,
        deviation=grid(dev),
        voltage=grid(volt),
        crashed=grid(crashed),
        random_deviation=grid(gen).mean(axis=-1),
        nominal_deviation=np.asarray(dev[0]),
        nominal_voltage=np.asarray(volt[0]),
        nominal_random_deviation=np.asarray(gen[0]).mean(axis=-1),
        ranges=ranges,
        nominal_point=np.asarray(
            [[1.0 if x.factor else float(getattr(train[a].plant, x.field)) for x in axes] for a in names]
        ),
        wall_s=wall,
    )


def compute(
    study: Path, axes: list[Axis], n_profiles: int = N_GENERALIZATION_PROFILES, arms: list[str] | None = None
) -> MapResult:
    """Evaluate the final policies of the finished study in ``study`` on the grid."""
    return evaluate(load_study(study, axes, arms), axes, n_profiles)


def _ranges_in_grid(params, axes: list[Axis]) -> dict:
    """An arm's training ranges ``{field: [low, high]}``: on a factor axis as multiples of its
    nominal, else in the field's unit."""
    factor = {a.field for a in axes if a.factor}
    out = {}
    for field, r in params.randomization.table().items():
        base = float(getattr(params.plant, field)) if field in factor else 1.0
        out[field] = [r["low"] / base, r["high"] / base]
    return out


def _check_out(out: Path, force: bool) -> bool:
    """Make ``--out`` ready before anything compiles: a directory this command may write (one
    line otherwise); a previous map there is refused unless ``force`` (its files are then
    removed, so that no ARM.png of another map stays); whether the directory was created."""
    if out.is_symlink() and not out.exists():
        raise ConfigError(f"--out {out}: a symbolic link to {os.readlink(out)}, which does not exist")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    if out.is_dir():
        entries = sorted(p.name for p in out.iterdir())
        foreign = [e for e in entries if not (e in out_dir.MAP_FILES or e.endswith(".png"))]
        if foreign:
            raise ConfigError(
                f"--out {out}: holds files a robustness map does not write ({', '.join(foreign[:5])}); "
                f"give --out a new or empty directory"
            )
        if entries and not force:
            raise ConfigError(
                f"--out {out}: holds a robustness map already; --force to replace it, --out DIR to "
                f"write elsewhere, or --rerender to redraw it from its files"
            )
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".probe."):
            pass
    except OSError as err:
        raise ConfigError(f"--out {out}: cannot write there ({err.strerror or err})") from None
    return created


def main(argv=None) -> int:
    p = OneLineParser(
        prog="python -m aero_jax.analysis.robustness_map",
        description="every final policy of a finished study on a grid of plants",
    )
    p.add_argument("study", type=Path, help="a finished sweep's output directory (holding policies.json)")
    p.add_argument(
        "--grid",
        action="append",
        metavar="FIELD=LO:HI:N",
        help=f"a grid axis, repeatable (one or two; FIELD*=LO:HI:N: multiples of the nominal); "
        f"default {' '.join(DEFAULT_GRID)}",
    )
    p.add_argument(
        "--random-profiles",
        type=int,
        default=N_GENERALIZATION_PROFILES,
        help="seeded random 80 s profiles per plant (the study's generalization set)",
    )
    p.add_argument("--arms", help="comma-separated subset of the study's arms")
    p.add_argument("--out", type=Path, help=f"output directory (default STUDY/{DEFAULT_SUBDIR})")
    p.add_argument("--force", action="store_true", help="replace a robustness map already in --out")
    p.add_argument(
        "--rerender",
        action="store_true",
        help="STUDY is a map's directory: write its tables and figures again from its files",
    )
    args = p.parse_args(argv)

    if args.rerender:
        try:
            render.write_views(render.load(args.study), args.study)
        except (ValueError, OSError) as err:
            print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
            return 2
        return 0
    out, created = args.out or args.study / DEFAULT_SUBDIR, False
    try:
        if not (args.study / "manifest.json").is_file():
            raise ConfigError(f"{args.study}: no manifest.json: not a finished study (its manifest is written last)")
        if not 1 <= args.random_profiles <= 1000:
            raise ConfigError(f"--random-profiles {args.random_profiles}: must be from 1 to 1000")
        axes = [_parse_axis(t) for t in (args.grid or DEFAULT_GRID)]
        _check_axis_set(axes)
        arms = args.arms.split(",") if args.arms else None
        loaded = load_study(args.study, axes, arms)
        created = _check_out(out, args.force)
        print(
            f"[robustness_map] {args.study}: {' x '.join(f'{a.field} {len(a.values)}' for a in axes)} plants, "
            f"the profile and {args.random_profiles} random profiles; compiling ...",
            file=sys.stderr,
            flush=True,
        )
        result = evaluate(loaded, axes, args.random_profiles)
        for old in out.iterdir() if args.force else ():
            old.unlink()  # the previous map's own files (checked above): no ARM.png of it stays
        render.write(result, out, args.study, argv if argv is not None else sys.argv[1:], provenance.record())
    except (ConfigError, FileNotFoundError, ValueError, OSError) as err:
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # a refused or failed map leaves nothing behind
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2 if isinstance(err, (ConfigError, FileNotFoundError, ValueError)) else 1
    plants = math.prod(len(a.values) for a in axes)
    print(
        f"[robustness_map] {len(result.arms)} arms x {result.seeds} seeds x {plants} plants in "
        f"{result.wall_s:.0f} s (compile included) -> {out}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
