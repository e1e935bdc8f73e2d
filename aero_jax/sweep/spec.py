"""Sweep definitions: a TOML file of arms (a preset plus overrides) x seeds x steps.

Everything is validated here, before anything compiles: an unknown arm, a misspelled key or a
wrongly typed value raises :class:`aero_jax.config.ConfigError` naming the file, the key and
the valid choices. Format (see ``sweeps/ablations.toml``)::

    [sweep]
    seeds = 10                  # runs per arm (seed s uses jax.random.PRNGKey(seed_offset + s))
    total_timesteps = 1000000   # per run, rounded up to whole rollouts as SB3 does
    eval_freq = 10000
    chunk_iterations = 10       # PPO iterations per compiled chunk (checkpoint granularity)

    [ppo]                       # optional overrides of configs/ppo.toml
    learning_rate = 3e-4

    [arms."baseline+norm"]
    preset = "baseline"         # a table of configs/presets.toml
    reference = "baseline"      # the arm it is compared against (omit for a root arm)
    label = "Baseline with normalization"
    overrides = { normalize_observation = true, normalize_action = true }
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

from aero_jax.task import env as env_lib
from aero_jax.config import SWEEP_DIR, ConfigError, read_toml
from aero_jax.learner.ppo import PPOConfig

DEFAULT_SEEDS = 10
"""Seeds per arm when ``[sweep] seeds`` is not given (the paper's 10)."""

_SWEEP_KEYS = {
    "seeds": int, "total_timesteps": int, "eval_freq": int, "chunk_iterations": int,
    "seed_offset": int, "description": str,
}
_ARM_KEYS = {"preset": str, "reference": str, "label": str, "overrides": dict}
_TOP_KEYS = {"sweep", "ppo", "arms"}


@dataclasses.dataclass(frozen=True)
class ArmSpec:
    name: str
    preset: str
    overrides: dict
    reference: str | None
    label: str

    def env_params(self, where: str = "") -> env_lib.EnvParams:
        try:
            return env_lib.make_params(self.preset, where=where, **self.overrides)
        except ConfigError:
            raise
        except ValueError as err:  # make_params' errors, already naming the field and range
            raise ConfigError(str(err)) from None

    def as_dict(self) -> dict:
        return {"preset": self.preset, "overrides": self.overrides, "reference": self.reference,
                "label": self.label}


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

    @property
    def arm_names(self) -> list[str]:
        return [a.name for a in self.arms]

    def arm(self, name: str) -> ArmSpec:
        return self.arms[self.arm_names.index(name)]

    def ppo_config(self) -> PPOConfig:
        return PPOConfig.from_defaults(
            where=f"{self.path}: [ppo]", total_timesteps=self.total_timesteps,
            eval_freq=self.eval_freq, **self.ppo_overrides)

    def env_params(self) -> list[env_lib.EnvParams]:
        return [a.env_params(where=f"{self.path}: arms.{a.name}.overrides") for a in self.arms]

    def config_hash(self) -> str:
        """Hash of everything that determines the results (not the chunking)."""
        blob = json.dumps({
            "arms": {a.name: a.as_dict() for a in self.arms}, "seeds": self.seeds,
            "total_timesteps": self.total_timesteps, "eval_freq": self.eval_freq,
            "seed_offset": self.seed_offset,
            "ppo": dataclasses.asdict(self.ppo_config()),
        }, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def select(self, arms: list[str] | None = None, seeds: int | None = None,
               steps: int | None = None) -> "SweepSpec":
        """The command line's ``--arms``, ``--seeds``, ``--steps`` applied."""
        spec = self
        if arms:
            unknown = [a for a in arms if a not in self.arm_names]
            if unknown:
                raise ConfigError(f"--arms: unknown arm(s) {', '.join(unknown)}; valid arms in "
                                  f"{self.path}: {', '.join(self.arm_names)}")
            spec = dataclasses.replace(spec, arms=tuple(a for a in self.arms if a.name in arms))
        if seeds is not None:
            if seeds < 1:
                raise ConfigError(f"--seeds must be >= 1, got {seeds}")
            spec = dataclasses.replace(spec, seeds=seeds)
        if steps is not None:
            if steps < 1:
                raise ConfigError(f"--steps must be >= 1, got {steps}")
            spec = dataclasses.replace(spec, total_timesteps=steps)
        return spec


def available_sweeps() -> list[str]:
    """Names of the TOML files in ``sweeps/``."""
    return sorted(p.stem for p in SWEEP_DIR.glob("*.toml"))


def resolve(name_or_path: str) -> Path:
    """A sweep name (``ablations``) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError(f"{p}: no such sweep file")
        return p
    candidate = SWEEP_DIR / f"{name_or_path}.toml"
    if not candidate.is_file():
        raise ConfigError(f"unknown sweep {name_or_path!r}; valid sweeps: {', '.join(available_sweeps())} "
                          f"(or a path to a .toml file)")
    return candidate


def _check_keys(where: str, table: dict, schema: dict) -> None:
    for key, value in table.items():
        if key not in schema:
            raise ConfigError(f"{where}: unknown key {key!r}; valid keys: {', '.join(sorted(schema))}")
        want = schema[key]
        ok = isinstance(value, want) and not (want is int and isinstance(value, bool))
        if not ok:
            raise ConfigError(f"{where}: key {key!r} must be of type {want.__name__}, "
                              f"got {type(value).__name__} {value!r}")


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


def load(name_or_path: str) -> SweepSpec:
    """Parse and validate a sweep file (every arm's params are built once to check them)."""
    path = resolve(name_or_path)
    raw = read_toml(path)
    where = str(path)
    for key in raw:
        if key not in _TOP_KEYS:
            raise ConfigError(f"{where}: unknown table [{key}]; valid tables: {', '.join(sorted(_TOP_KEYS))}")
    sweep = raw.get("sweep", {})
    if not isinstance(sweep, dict):
        raise ConfigError(f"{where}: [sweep] must be a table")
    _check_keys(f"{where}: [sweep]", sweep, _SWEEP_KEYS)
    for key in ("seeds", "total_timesteps", "eval_freq", "chunk_iterations"):
        if key in sweep and sweep[key] < 1:
            raise ConfigError(f"{where}: [sweep] {key} must be >= 1, got {sweep[key]}")
    arms_raw = raw.get("arms")
    if not isinstance(arms_raw, dict) or not arms_raw:
        raise ConfigError(f"{where}: needs at least one [arms.NAME] table")
    presets = env_lib.preset_names()
    arms = []
    for name, table in arms_raw.items():
        w = f"{where}: arms.{name}"
        if not isinstance(table, dict):
            raise ConfigError(f"{w}: must be a table with keys {', '.join(sorted(_ARM_KEYS))}")
        _check_keys(w, table, _ARM_KEYS)
        if "preset" not in table:
            raise ConfigError(f"{w}: missing key 'preset'; valid presets: {', '.join(presets)}")
        if table["preset"] not in presets:
            raise ConfigError(f"{w}: preset {table['preset']!r} unknown; valid presets: {', '.join(presets)}")
        arms.append(ArmSpec(name=name, preset=table["preset"], overrides=dict(table.get("overrides", {})),
                            reference=table.get("reference"), label=table.get("label", name)))
    names = [a.name for a in arms]
    for a in arms:
        if a.reference is not None and a.reference not in names:
            raise ConfigError(f"{where}: arms.{a.name}: reference {a.reference!r} is not an arm of "
                              f"this sweep; valid arms: {', '.join(names)}")
    ppo_overrides = raw.get("ppo", {})
    if not isinstance(ppo_overrides, dict):
        raise ConfigError(f"{where}: [ppo] must be a table")
    spec = SweepSpec(
        name=path.stem, path=where, arms=tuple(arms),
        seeds=sweep.get("seeds", DEFAULT_SEEDS), total_timesteps=sweep.get("total_timesteps", 1_000_000),
        eval_freq=sweep.get("eval_freq", 10_000), chunk_iterations=sweep.get("chunk_iterations", 10),
        seed_offset=sweep.get("seed_offset", 0), ppo_overrides=ppo_overrides,
        description=sweep.get("description", ""),
    )
    spec.ppo_config()  # validates [ppo]
    spec.env_params()  # validates every arm's overrides
    return spec
