"""Sweep definitions: a TOML file of arms (a preset plus overrides) x seeds x steps.

Everything is validated here, before anything compiles: an unknown arm, a misspelled key or a
wrongly typed value raises :class:`aero_jax.config.ConfigError` naming the file, the key and
the valid choices. Format (see ``sweeps/ablations.toml``)::

    [sweep]
    seeds = 10                  # runs per arm (seed s uses jax.random.PRNGKey(seed_offset + s))
    total_timesteps = 1000000   # per run, rounded up to whole rollouts as SB3 does
    eval_freq = 10000
    chunk_iterations = 10       # PPO iterations per compiled chunk (checkpoint granularity)

    [ppo]                       # optional overrides of PPOConfig's SB3 defaults
    learning_rate = 3e-4

    [arms."baseline+norm"]
    preset = "baseline"         # a table of configs/presets.toml
    reference = "baseline"      # the arm it is compared against (omit for a root arm)
    label = "Baseline with normalization"
    overrides = { normalize_observation = true, normalize_action = true }
    ppo = { learning_rate = 1e-4 }  # this arm's PPO settings (traced fields only)
    randomize = { thrust_scale = { low = 0.7, high = 1.3 }, Dp = { low = 0.7, high = 1.5, factor = true } }
    randomize_from = { file = "identified_plant.toml", k = 3 }  # value +- k std of an identification

    [[reference_rows]]          # rows that are not arms (a classical controller, a device run)
    arm = "LQI (model-based)"
    deviation_mean = 2.42
    voltage_mean = 4.15
    source = "python -m aero_jax.classical"

An arm's ``ppo`` may set any of ``PPOConfig``'s traced fields (``ppo.TRACED_FIELDS``): they
are stacked along the run axis and train in the same compiled program. A static field
(``ppo.STATIC_FIELDS``: shapes and loop lengths) in an arm is refused; put it in ``[ppo]``.
The command line's ``--set FIELD=VALUE`` and ``--plant FILE.toml`` apply one override to
every arm (:meth:`SweepSpec.with_overrides`); ``--randomize-from FILE.toml --randomize-k K``
gives every arm the ranges of an identification (:meth:`SweepSpec.with_randomization`).

An arm's ``randomize`` table draws each training episode's plant from ranges
(:mod:`aero_jax.task.randomization`; ``randomize_from`` reads them from an identification, its
path relative to the working directory like ``--plant``'s, and an explicit ``randomize`` entry
wins for its field); the evaluations stay on the arm's nominal plant.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import re
import tomllib
from pathlib import Path

import jax
import numpy as np

from aero_jax.config import (
    ConfigError,
    check_keys,
    check_value,
    read_toml,
    resolve_named_toml,
    sweep_dir,
    toml_key,
    toml_value,
)
from aero_jax.learner import ppo as ppo_lib
from aero_jax.learner.ppo import PPOConfig
from aero_jax.task import env as env_lib
from aero_jax.task.randomization import PlantRanges, ranges_from_identification
from aero_jax.task.randomization import resolve as resolve_ranges

DEFAULT_SEEDS = 10
"""Seeds per arm when ``[sweep] seeds`` is not given (the paper's 10)."""

_SWEEP_KEYS = {
    "seeds": int,
    "total_timesteps": int,
    "eval_freq": int,
    "chunk_iterations": int,
    "seed_offset": int,
    "description": str,
}
_ARM_KEYS = {
    "preset": str,
    "reference": str,
    "label": str,
    "overrides": dict,
    "ppo": dict,
    "randomize": dict,
    "randomize_from": dict,
}
_TOP_KEYS = {"sweep", "ppo", "arms", "reference_rows"}
_REFERENCE_ROW_KEYS = {
    "arm": str,
    "seeds": int,
    "steps_to_4_mean": (int, float),
    "deviation_mean": (int, float),
    "voltage_mean": (int, float),
    "generalization_mean": (int, float),
    "source": str,
}
SEED_OFFSET_MAX = 2**31 - 1 - 10_000
"""``PRNGKey(seed)`` takes the seed modulo 2^32 (2^32 is the key of 0): offsets stay well inside."""


_BARE_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*")
"""A ``--set`` value that is not TOML but a plain word: taken as a string."""


@dataclasses.dataclass(frozen=True)
class ArmSpec:
    name: str
    preset: str
    overrides: dict
    reference: str | None
    label: str
    ppo: dict = dataclasses.field(default_factory=dict)
    """This arm's values of traced PPO fields (``ppo.TRACED_FIELDS``)."""
    randomize: dict = dataclasses.field(default_factory=dict)
    """Ranges of the plant drawn per training episode (``{field: {low, high, log, factor}}``,
    an identification's already turned into absolute ranges); empty: a fixed plant."""
    randomize_from: dict = dataclasses.field(default_factory=dict)
    """Where identification ranges came from (``{"file": name, "k": k}``), for the record."""

    def env_params(self, where: str = "", arm_where: str = "") -> env_lib.EnvParams:
        """The arm's environment; ``where`` names the overrides in errors, ``arm_where`` the arm."""
        params = env_lib.make_params(self.preset, where=where, **self.overrides)
        if not self.randomize:
            return params
        return params.replace(randomization=resolve_ranges(self.randomize, params.plant, f"{arm_where}.randomize"))

    def as_dict(self) -> dict:
        d = {"preset": self.preset, "overrides": self.overrides, "reference": self.reference, "label": self.label}
        # Each key only when set, so the hashes of sweeps that predate it hold.
        extra = {
            k: v
            for k, v in (("ppo", self.ppo), ("randomize", self.randomize), ("randomize_from", self.randomize_from))
            if v
        }
        return {**d, **extra}


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    name: str
    path: str
    arms: tuple[ArmSpec, ...]
    seeds: int
    total_timesteps: int
    eval_freq: int
    chunk_iterations: int
    seed_offset: int
    ppo_overrides: dict
    description: str = ""
    reference_rows: tuple = ()
    """Rows that are not arms, given as data in the sweep file (``[[reference_rows]]``)."""
    global_overrides: dict = dataclasses.field(default_factory=dict)
    """``--set``/``--plant`` overrides applied to every arm (recorded in the manifest)."""
    dropped_references: dict = dataclasses.field(default_factory=dict)
    """``{arm: its reference}`` for arms whose reference ``--arms`` left out (no z for them)."""

    @property
    def packaged(self) -> bool:
        """Whether the sweep file is one of those shipped with aero_jax (``sweeps/``)."""
        return self.path.startswith("sweeps/")

    def display_path(self, out) -> str:
        """The sweep file as a manifest in ``out`` records it: ``sweeps/NAME.toml`` for a packaged
        sweep, else relative to ``out`` (no machine's absolute paths)."""
        return self.path if self.packaged else os.path.relpath(Path(self.path).resolve(), Path(out).resolve())

    @property
    def arm_names(self) -> list[str]:
        return [a.name for a in self.arms]

    def arm(self, name: str) -> ArmSpec:
        return self.arms[self.arm_names.index(name)]

    def resolve(self) -> "ResolvedSweep":
        """Everything the runner needs, built and validated once (:class:`ResolvedSweep`)."""
        return ResolvedSweep.of(self)

    def tables(self) -> dict:
        """The sweep as the tables of a sweep file (what :func:`from_table` reads): the command
        line's overrides folded into the arms, an identification's ranges as the ``randomize``
        table they became (the file they came from is not needed to read it)."""
        sweep = {
            "description": self.description,
            "seeds": self.seeds,
            "total_timesteps": self.total_timesteps,
            "eval_freq": self.eval_freq,
            "chunk_iterations": self.chunk_iterations,
            "seed_offset": self.seed_offset,
        }
        arms = {}
        for a in self.arms:
            table = {
                "preset": a.preset,
                **({"reference": a.reference} if a.reference is not None else {}),
                "label": a.label,
            }
            table.update(
                {k: v for k, v in (("overrides", a.overrides), ("ppo", a.ppo), ("randomize", a.randomize)) if v}
            )
            arms[a.name] = table
        raw = {
            "sweep": sweep,
            "ppo": {k: list(v) if isinstance(v, tuple) else v for k, v in self.ppo_overrides.items()},
            "arms": arms,
        }
        if self.reference_rows:
            raw["reference_rows"] = [dict(r) for r in self.reference_rows]
        return raw

    def to_toml(self, comment: str = "") -> str:
        """The sweep file of this sweep: ``build(path)`` of the text, written to ``path``,
        resolves to the same sweep (the same :attr:`ResolvedSweep.hash_parts`: the same numbers),
        ``randomize_from``'s record aside (its ranges are written as ``randomize``). ``comment``:
        lines written first, as TOML comments."""
        raw = self.tables()
        lines = [f"# {line}".rstrip() for line in comment.splitlines()] + ([""] if comment else [])
        lines += ["[sweep]", *(f"{k} = {toml_value(v)}" for k, v in raw["sweep"].items()), ""]
        if raw["ppo"]:
            lines += ["[ppo]", *(f"{k} = {toml_value(v)}" for k, v in raw["ppo"].items()), ""]
        for name, table in raw["arms"].items():
            lines += [f"[arms.{toml_key(name)}]", *(f"{k} = {toml_value(v)}" for k, v in table.items()), ""]
        for row in raw.get("reference_rows", []):
            lines += ["[[reference_rows]]", *(f"{k} = {toml_value(v)}" for k, v in row.items()), ""]
        return "\n".join(lines)

    def with_overrides(self, sets: list[str] | None = None, plant_file=None) -> "SweepSpec":
        """``--set FIELD=VALUE`` (an environment field for every arm, or a PPO field for the
        sweep) and ``--plant FILE.toml`` (plant fields for every arm) applied; the overrides win
        over the arms' own. The values are validated by :meth:`resolve`."""
        env_over, ppo_over = {}, {}
        if plant_file is not None:
            try:
                env_over.update(env_lib.read_plant_overrides(plant_file))
            except ConfigError as err:
                raise ConfigError(f"--plant {err}") from None
        for item in sets or []:
            name, sep, text = item.partition("=")
            name = name.strip()
            if not sep or not name:
                raise ConfigError(f"--set {item!r}: expected FIELD=VALUE (a TOML value: 1.5, true, [0.0, 0.1])")
            try:
                value = tomllib.loads(f"v = {text.strip()}")["v"]
            except tomllib.TOMLDecodeError:
                if not _BARE_WORD.fullmatch(text.strip()):
                    raise ConfigError(
                        f"--set {item!r}: {text!r} is not a TOML value (a number, true/false, a list, a string)"
                    ) from None
                value = text.strip()  # a bare word is a string (--set precision=bf16); its field checks it
            if name in ppo_lib.FIELDS:
                ppo_over[name] = value
            elif name in env_lib.field_names():
                env_over[name] = value
            else:
                raise ConfigError(
                    f"--set {name}: unknown field; valid fields: {', '.join(env_lib.field_names())}"
                    f"; PPO fields: {', '.join(sorted(ppo_lib.FIELDS))}"
                )
        if not env_over and not ppo_over:
            return self
        arms = []
        for a in self.arms:
            own = {k: v for k, v in a.overrides.items() if _field_of(k) not in {_field_of(n) for n in env_over}}
            arm_ppo = {k: v for k, v in a.ppo.items() if k not in ppo_over}
            arms.append(dataclasses.replace(a, overrides={**own, **env_over}, ppo=arm_ppo))
        if "total_timesteps" in ppo_over or "eval_freq" in ppo_over:
            raise ConfigError("--set: total_timesteps and eval_freq are [sweep] keys; use --steps or the sweep file")
        return dataclasses.replace(
            self,
            arms=tuple(arms),
            ppo_overrides={**self.ppo_overrides, **ppo_over},
            global_overrides={
                **self.global_overrides,
                **env_over,
                **ppo_over,
                **({"plant_file": Path(plant_file).name} if plant_file else {}),
            },
        )

    def with_randomization(self, randomize_from=None, k=None) -> "SweepSpec":
        """``--randomize-from FILE.toml --randomize-k K``: every arm trains on the ranges value
        +- K std of the identification in FILE (its fields replace the arm's own ranges of the
        same fields). Both flags or neither."""
        if randomize_from is None and k is None:
            return self
        if randomize_from is None or k is None:
            raise ConfigError(
                "--randomize-from and --randomize-k go together: the file of an identification "
                "and how many standard deviations each range spans (e.g. --randomize-k 3)"
            )
        table = ranges_from_identification(randomize_from, k, "--randomize-k")
        origin = {"file": Path(randomize_from).name, "k": float(k)}
        arms = tuple(
            dataclasses.replace(a, randomize={**a.randomize, **table}, randomize_from=origin) for a in self.arms
        )
        return dataclasses.replace(
            self, arms=arms, global_overrides={**self.global_overrides, "randomize_from": origin}
        )

    def select(self, arms: list[str] | None = None, seeds: int | None = None, steps: int | None = None) -> "SweepSpec":
        """The command line's ``--arms``, ``--seeds``, ``--steps`` applied."""
        spec = self
        if arms is not None:
            if not arms or any(not a.strip() for a in arms):
                raise ConfigError(
                    f"--arms {','.join(arms)!r}: give one or more arm names, separated by commas; "
                    f"valid arms in {self.path}: {', '.join(self.arm_names)}"
                )
            if ",".join(arms) in self.arm_names:  # one arm whose name has commas (--arms "a|b,c")
                arms = [",".join(arms)]
            unknown = [a for a in arms if a not in self.arm_names]
            if unknown:
                raise ConfigError(
                    f"--arms: unknown arm(s) {', '.join(unknown)}; valid arms in "
                    f"{self.path}: {', '.join(self.arm_names)}"
                )
            kept = tuple(a for a in self.arms if a.name in arms)
            # A reference outside the subset: the row is reported without z (and says why).
            spec = dataclasses.replace(
                spec,
                arms=tuple(
                    a
                    if a.reference in arms or a.reference is None
                    else dataclasses.replace(
                        a, reference=None, label=f"{a.label} (no z: its reference {a.reference} is not in --arms)"
                    )
                    for a in kept
                ),
            )
            spec = dataclasses.replace(
                spec,
                dropped_references={
                    a.name: a.reference for a in kept if a.reference is not None and a.reference not in arms
                },
            )
        if seeds is not None:
            if seeds < 1:
                raise ConfigError(f"--seeds must be >= 1, got {seeds}")
            spec = dataclasses.replace(spec, seeds=seeds)
        if steps is not None:
            if steps < 1:
                raise ConfigError(f"--steps must be >= 1, got {steps}")
            spec = dataclasses.replace(spec, total_timesteps=steps)
        return spec


def _field_of(key: str) -> str:
    """The field an override key sets (``end_stop_deg`` sets ``end_stop``)."""
    return key[:-4] if key.endswith("_deg") and key[:-4] in env_lib.ANGLE_FIELDS else key


def available_sweeps() -> list[str]:
    """Names of the TOML files in ``sweeps/``."""
    return sorted(p.name[:-5] for p in sweep_dir().iterdir() if p.name.endswith(".toml"))


def resolve(name_or_path: str) -> Path:
    """A sweep name (``ablations``) or a path to a TOML file."""
    return resolve_named_toml(name_or_path, sweep_dir(), "sweep")


def planned_runs(name_or_path: str, arms: list[str] | None = None, seeds: int | None = None) -> int | None:
    """The number of runs (arms x seeds) a sweep file plans, from the TOML alone, or None if
    the file does not parse. Needs no JAX backend, so the caller can still choose the XLA
    device count; :func:`load` reports any problem in the file in full."""
    try:
        raw = read_toml(resolve(name_or_path))
        n_arms = len([a for a in raw["arms"] if not arms or a in arms])
        n_seeds = seeds if seeds is not None else raw.get("sweep", {}).get("seeds", DEFAULT_SEEDS)
        return n_arms * n_seeds if isinstance(n_seeds, int) and n_arms * n_seeds > 0 else None
    except (ConfigError, KeyError, TypeError, AttributeError, OSError):
        return None


def _sweep_table(raw: dict, where: str) -> dict:
    """The checked ``[sweep]`` table."""
    sweep = raw.get("sweep", {})
    if not isinstance(sweep, dict):
        raise ConfigError(f"{where}: [sweep] must be a table")
    check_keys(f"{where}: [sweep]", sweep, _SWEEP_KEYS)
    for key in ("seeds", "total_timesteps", "eval_freq", "chunk_iterations"):
        if key in sweep and sweep[key] < 1:
            raise ConfigError(f"{where}: [sweep] {key} = {sweep[key]} must be >= 1")
    if not 0 <= sweep.get("seed_offset", 0) <= SEED_OFFSET_MAX:
        raise ConfigError(
            f"{where}: [sweep] seed_offset = {sweep['seed_offset']} is outside its valid range "
            f"[0, {SEED_OFFSET_MAX}] (PRNGKey takes seeds modulo 2^32)"
        )
    return sweep


def _arm(name: str, table, where: str, presets: list[str]) -> ArmSpec:
    """One checked ``[arms.NAME]`` table."""
    w = f"{where}: arms.{name}"
    if not name.strip():
        raise ConfigError(f"{where}: arms.{name!r}: an arm's name must not be empty")
    if not isinstance(table, dict):
        raise ConfigError(f"{w}: must be a table with keys {', '.join(sorted(_ARM_KEYS))}")
    check_keys(w, table, _ARM_KEYS)
    if "preset" not in table:
        raise ConfigError(f"{w}: missing key 'preset'; valid presets: {', '.join(presets)}")
    if table["preset"] not in presets:
        raise ConfigError(f"{w}: preset {table['preset']!r} unknown; valid presets: {', '.join(presets)}")
    arm_ppo = dict(table.get("ppo", {}))
    for key in arm_ppo:
        if key in ppo_lib.STATIC_FIELDS:
            raise ConfigError(
                f"{w}.ppo: {key} is a static PPO field (it sets shapes or loop lengths, the "
                f"same for every run of one program); set it in [ppo] or run the arm as its "
                f"own sweep; an arm may set: {', '.join(ppo_lib.TRACED_FIELDS)}"
            )
        if key not in ppo_lib.TRACED_FIELDS:
            raise ConfigError(f"{w}.ppo: unknown PPO field {key!r}; an arm may set: {', '.join(ppo_lib.TRACED_FIELDS)}")
    randomize, origin = _arm_randomization(w, table)
    return ArmSpec(
        name=name,
        preset=table["preset"],
        overrides=dict(table.get("overrides", {})),
        reference=table.get("reference"),
        label=table.get("label", name),
        ppo=arm_ppo,
        randomize=randomize,
        randomize_from=origin,
    )


def _arm_randomization(w: str, table: dict) -> tuple[dict, dict]:
    """An arm's ``randomize`` table with its ``randomize_from`` identification folded in (the
    values are checked against the nominal plant when the sweep is resolved)."""
    own = dict(table.get("randomize", {}))
    source = table.get("randomize_from")
    if source is None:
        return own, {}
    if set(source) != {"file", "k"} or not isinstance(source["file"], str):
        raise ConfigError(
            f'{w}.randomize_from: must be {{ file = "PLANT.toml", k = STDS }} (an identification\'s '
            f"plant file and how many standard deviations each range spans); got {source!r}"
        )
    derived = ranges_from_identification(source["file"], source["k"], f"{w}.randomize_from")
    return {**derived, **own}, {"file": Path(source["file"]).name, "k": float(source["k"])}


def _arms(raw: dict, where: str) -> tuple[ArmSpec, ...]:
    """The checked arms, each reference an arm of the sweep."""
    arms_raw = raw.get("arms")
    if not isinstance(arms_raw, dict) or not arms_raw:
        raise ConfigError(f"{where}: needs at least one [arms.NAME] table")
    presets = env_lib.preset_names()
    arms = tuple(_arm(name, table, where, presets) for name, table in arms_raw.items())
    names = [a.name for a in arms]
    for a in arms:
        if a.reference is not None and a.reference not in names:
            raise ConfigError(
                f"{where}: arms.{a.name}: reference {a.reference!r} is not an arm of "
                f"this sweep; valid arms: {', '.join(names)}"
            )
    return arms


def _ppo_table(raw: dict, where: str) -> dict:
    ppo_overrides = raw.get("ppo", {})
    if not isinstance(ppo_overrides, dict):
        raise ConfigError(f"{where}: [ppo] must be a table")
    for key in ("total_timesteps", "eval_freq"):
        if key in ppo_overrides:
            raise ConfigError(f"{where}: [ppo] {key}: set it in [sweep] (it is the sweep's budget)")
    return ppo_overrides


def _reference_rows(raw: dict, where: str) -> tuple[dict, ...]:
    rows = raw.get("reference_rows", [])
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise ConfigError(f"{where}: reference_rows must be an array of tables ([[reference_rows]])")
    for i, row in enumerate(rows):
        check_reference_row(f"{where}: reference_rows[{i}]", row)
    return tuple(rows)


def check_reference_row(where: str, row: dict) -> None:
    """A row that is not an arm: known keys of their types, an ``arm`` name, finite numbers."""
    check_keys(where, row, _REFERENCE_ROW_KEYS)
    if "arm" not in row:
        raise ConfigError(f"{where}: missing key 'arm' (the row's name)")
    for key, value in row.items():
        if isinstance(value, float) and not np.isfinite(value):
            raise ConfigError(f"{where}: {key} = {value!r} must be a finite number")


def load(name_or_path: str) -> SweepSpec:
    """Parse a sweep file and check its structure (tables, keys, types, presets, references);
    the values are checked when it is resolved (:func:`build`, :meth:`SweepSpec.resolve`)."""
    path = resolve(name_or_path)
    raw = read_toml(path)
    packaged = Path(str(path)).resolve().parent == Path(str(sweep_dir())).resolve()
    where = f"sweeps/{path.name}" if packaged else str(path)
    return from_table(raw, where, path.name[:-5] if path.name.endswith(".toml") else path.name)


def from_table(raw: dict, where: str, name: str) -> SweepSpec:
    """A sweep from its tables as ``tomllib`` parses them (what a file holds), with the checks of
    :func:`load`; ``where`` names it in messages and manifests (its path), ``name`` is its name.
    For callers that build a sweep in memory (``python -m aero_jax.tune``) without text."""
    for key in raw:
        if key not in _TOP_KEYS:
            raise ConfigError(f"{where}: unknown table [{key}]; valid tables: {', '.join(sorted(_TOP_KEYS))}")
    sweep = _sweep_table(raw, where)
    return SweepSpec(
        name=name,
        path=where,
        arms=_arms(raw, where),
        seeds=sweep.get("seeds", DEFAULT_SEEDS),
        total_timesteps=sweep.get("total_timesteps", 1_000_000),
        eval_freq=sweep.get("eval_freq", 10_000),
        chunk_iterations=sweep.get("chunk_iterations", 10),
        seed_offset=sweep.get("seed_offset", 0),
        ppo_overrides=_ppo_table(raw, where),
        description=sweep.get("description", ""),
        reference_rows=_reference_rows(raw, where),
    )


def build(
    name_or_path: str,
    arms: list[str] | None = None,
    seeds: int | None = None,
    steps: int | None = None,
    sets: list[str] | None = None,
    plant_file=None,
    randomize_from=None,
    randomize_k=None,
) -> "ResolvedSweep":
    """A sweep file with the command line's selections and overrides, resolved: the one way in.

    Raises :class:`aero_jax.config.ConfigError` naming the file (or the flag), the key and the
    valid choices for anything wrong, before anything compiles.
    """
    spec = load(name_or_path).select(arms=arms, seeds=seeds, steps=steps).with_overrides(sets, plant_file)
    return spec.with_randomization(randomize_from, randomize_k).resolve()


# --------------------------------------------------------------------------------------
# The resolved sweep
# --------------------------------------------------------------------------------------

_ISA_FLAGS = (
    "sse4_2",
    "avx",
    "avx2",
    "fma",
    "avx512f",
    "avx512bw",
    "avx512vl",
    "avx512_bf16",
    "avx512_fp16",
    "amx_bf16",
    "amx_tile",
    "asimd",
    "sve",
)
"""CPU features XLA's CPU backend compiles for: another set, another program (float-level
differences)."""
_DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"


def numerics_settings() -> dict:
    """The settings outside the sweep file that change the numbers: JAX's PRNG configuration and
    x64 mode, ``XLA_FLAGS`` (less the host device count, which the layout records), the CPU
    features XLA compiles for, and the jax/jaxlib versions. A resume must find them unchanged."""
    import jaxlib

    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(_DEVICE_COUNT_FLAG))
    isa = []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                have = set(line.split(":", 1)[1].split())
                isa = [f for f in _ISA_FLAGS if f in have]
                break
    except OSError:
        pass
    return {
        "jax": jax.__version__,
        "jaxlib": getattr(jaxlib, "__version__", "?"),
        "jax_threefry_partitionable": bool(jax.config.jax_threefry_partitionable),
        "jax_default_prng_impl": str(jax.config.jax_default_prng_impl),
        "jax_enable_x64": bool(jax.config.jax_enable_x64),
        "xla_flags": flags,
        "cpu_isa": ",".join(isa) or platform.machine(),
    }


def env_record(params: env_lib.EnvParams) -> dict:
    """Every field of an arm's resolved environment, as hashable text (the preset's and the plant
    file's contents, not only their names)."""
    f, p = params.formulation, params.plant
    record = {
        **{k.name: repr(np.asarray(getattr(f, k.name)).tolist()) for k in dataclasses.fields(f)},
        **{k.name: repr(np.asarray(getattr(p, k.name)).tolist()) for k in dataclasses.fields(p)},
    }
    if params.randomization is not None:  # (absent without ranges: the hashes of fixed plants hold)
        record["randomization"] = repr(params.randomization.table())
    return record


@dataclasses.dataclass(frozen=True)
class ResolvedSweep:
    """A sweep with every value checked and every derived input built, once.

    ``spec`` is the declaration (arms, labels, references, reference rows, overrides);
    ``config`` the sweep's :class:`PPOConfig` (the static fields of every arm); ``arm_configs``
    each arm's config (its own traced fields); ``arm_env_params`` each arm's environment;
    ``per_run_ppo`` ``{traced field: values [R] (arm-major)}`` for the fields some arm sets
    itself (the only PPO inputs of the compiled program: a sweep without per-arm settings
    compiles the same program as before they existed); ``hash_parts`` what determines the
    numbers, less the run layout (:meth:`config_hash`).
    """

    spec: SweepSpec
    config: PPOConfig
    arm_configs: tuple[PPOConfig, ...]
    arm_env_params: tuple[env_lib.EnvParams, ...]
    per_run_ppo: dict
    hash_parts: dict

    @classmethod
    def of(cls, spec: SweepSpec) -> "ResolvedSweep":
        """Validate and build; :class:`ConfigError` names where each bad value came from."""
        from_cli = {k for k in spec.global_overrides if k in ppo_lib.FIELDS}
        file_ppo = {k: v for k, v in spec.ppo_overrides.items() if k not in from_cli}
        cli_ppo = {k: v for k, v in spec.ppo_overrides.items() if k in from_cli}
        PPOConfig.from_defaults(where=f"{spec.path}: [ppo]", **file_ppo)  # each value where it was written
        PPOConfig.from_defaults(where="--set", **cli_ppo)
        where = f"{spec.path}: [sweep] and [ppo]" + (" with --set" if cli_ppo else "")
        config = PPOConfig.from_defaults(
            where=where, total_timesteps=spec.total_timesteps, eval_freq=spec.eval_freq, **spec.ppo_overrides
        )
        arm_configs = tuple(
            config.replace(
                **{k: check_value(PPOConfig, k, v, f"{spec.path}: arms.{a.name}.ppo") for k, v in a.ppo.items()}
            )
            for a in spec.arms
        )
        from_set = [k for k in spec.global_overrides if k not in ppo_lib.FIELDS]
        env_params = tuple(
            a.env_params(
                where=f"{spec.path}: arms.{a.name}.overrides" + (" with --set/--plant" if from_set else ""),
                arm_where=f"{spec.path}: arms.{a.name}",
            )
            for a in spec.arms
        )
        if any(p.randomization is not None for p in env_params):
            # One program: the fixed-plant arms draw their nominal plant (PlantRanges.none()).
            env_params = tuple(
                p if p.randomization is not None else p.replace(randomization=PlantRanges.none()) for p in env_params
            )
        names = sorted({k for a in spec.arms for k in a.ppo})
        per_run = {
            k: np.repeat(np.asarray([getattr(c, k) for c in arm_configs], np.float32), spec.seeds) for k in names
        }
        hash_parts = {
            "arms": {a.name: a.as_dict() for a in spec.arms},
            "seeds": spec.seeds,
            "total_timesteps": spec.total_timesteps,
            "eval_freq": spec.eval_freq,
            "seed_offset": spec.seed_offset,
            "chunk_iterations": spec.chunk_iterations,
            "ppo": {k: str(v) for k, v in dataclasses.asdict(config).items()},
            "env": {a.name: env_record(p) for a, p in zip(spec.arms, env_params)},
            "numerics": numerics_settings(),
        }
        return cls(
            spec=spec,
            config=config,
            arm_configs=arm_configs,
            arm_env_params=env_params,
            per_run_ppo=per_run,
            hash_parts=json.loads(json.dumps(hash_parts, default=str)),
        )

    # The declaration's names, for the runner and the report.
    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def arms(self) -> tuple[ArmSpec, ...]:
        return self.spec.arms

    @property
    def arm_names(self) -> list[str]:
        return self.spec.arm_names

    @property
    def seeds(self) -> int:
        return self.spec.seeds

    @property
    def n_runs(self) -> int:
        return len(self.spec.arms) * self.spec.seeds

    def to_toml(self, comment: str = "") -> str:
        """:meth:`SweepSpec.to_toml` of the declaration: ``build`` of the written file gives back a
        sweep with these :attr:`hash_parts`."""
        return self.spec.to_toml(comment)

    def run_env_params(self) -> env_lib.EnvParams:
        """Env params ``[R]``, arm-major."""
        return env_lib.stack([p for p in self.arm_env_params for _ in range(self.seeds)])

    def hash_parts_with(self, layout: dict | None) -> dict:
        """:attr:`hash_parts` with the run layout (devices and runs at once, which change float
        summation order)."""
        return {**self.hash_parts, "layout": json.loads(json.dumps(layout or {}, default=str))}

    def config_hash(self, layout: dict | None = None) -> str:
        """The sha256 (16 hex digits) of :meth:`hash_parts_with` ``layout``."""
        blob = json.dumps(self.hash_parts_with(layout), sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]
