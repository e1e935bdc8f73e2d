"""A search's specification: the TOML file of ``python -m aero_jax.tune SPEC.toml``.

Everything is checked here, before anything compiles: each wrong key, value, range or
combination is one :class:`aero_jax.config.ConfigError` naming the file and the key. Format
(``aero_jax/tune/examples/*.toml``)::

    [search]
    description = "can tuning rescue the Baseline?"
    preset = "baseline"            # the formulation: a preset of configs/presets.toml ...
    overrides = { dead_zone = 1.0 }  # ... with overrides, as a sweep arm's
    plant = "identified_plant.toml"  # optional: a plant file ([plant] table), relative to this file
    objective = "final_deviation"  # or "steps_to_4", "auc" (OBJECTIVES); always minimised
    seeds = 3                      # S: seeds per trial; the objective is their mean
    trials_per_batch = 16          # K: a batch's K x S runs train as one compiled program
    trials = 64                    # a multiple of K (or: batches = 4)
    sampler = "tpe"                # or "random"
    sampler_seed = 0
    startup_trials = 10            # TPE: random trials before its model (Optuna's n_startup_trials)
    total_timesteps = 1000000      # per run
    eval_freq = 10000
    chunk_iterations = 10          # PPO iterations per checkpointed chunk
    seed_offset = 0                # run s of every trial starts from PRNGKey(seed_offset + s)
    best = 3                       # configurations best.toml reruns ...
    best_seeds = 10                # ... at this many seeds ...
    best_seed_offset = 3           # ... from this seed on (default: after the search's seeds)
    compare_with = "new_setting"   # optional: best.toml's reference arm, this preset untuned

    [ppo]                          # PPO settings every trial shares (SB3's defaults otherwise)
    hidden = [64, 64]

    [space.learning_rate]          # a traced field: a float range ...
    low = 1e-5
    high = 1e-2
    log = true                     # log-uniform (needs low > 0)

    [space.clip_range]             # ... or a categorical
    choices = [0.1, 0.2, 0.3]

    [space.n_epochs]               # a static field: choices only; each distinct combination
    choices = [5, 10, 20]          # of static values in a batch trains as its own program

The searchable fields are ``PPOConfig``'s traced fields (``ppo.TRACED_FIELDS``: per-run inputs of
one program) and the static :data:`SEARCHABLE_STATIC`; every value must lie in the field's
declared range, and every combination of static choices must make a valid ``PPOConfig``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import re
from importlib import resources
from pathlib import Path

from aero_jax.config import ConfigError, check_value, is_number, read_toml, resolve_named_toml
from aero_jax.learner import ppo as ppo_lib
from aero_jax.learner.ppo import PPOConfig
from aero_jax.sweep.spec import SEED_OFFSET_MAX

OBJECTIVES = {
    "final_deviation": "mean |theta - r| [deg] of the last evaluation (Table 2's deviation column)",
    "steps_to_4": "env steps to the first evaluation at or under 4 deg; a run that never gets there "
                  "counts the steps per run + 1",
    "auc": "mean deviation [deg] over every evaluation of the run (the area under the evaluation curve)",
}
"""The objectives, by name; each is per run, averaged over a trial's seeds, and minimised."""
SAMPLERS = ("tpe", "random")
SEARCHABLE_STATIC = ("n_steps", "batch_size", "n_epochs", "hidden")
"""The static PPO fields a space may search (choices only: each value is a program of its own)."""
SEARCHABLE = tuple(ppo_lib.TRACED_FIELDS) + SEARCHABLE_STATIC
BUDGET_KEYS = ("total_timesteps", "eval_freq")

_SEARCH_KEYS = {
    "description": str, "preset": str, "overrides": dict, "plant": str, "objective": str, "seeds": int,
    "trials_per_batch": int, "trials": int, "batches": int, "sampler": str, "sampler_seed": int,
    "startup_trials": int, "total_timesteps": int, "eval_freq": int, "chunk_iterations": int,
    "seed_offset": int, "best": int, "best_seeds": int, "best_seed_offset": int, "compare_with": str,
}
_POSITIVE = ("seeds", "trials_per_batch", "trials", "batches", "total_timesteps", "eval_freq", "chunk_iterations",
             "best", "best_seeds")
_TOP_TABLES = ("search", "ppo", "space")
_SPACE_KEYS = {"low", "high", "log", "choices"}
EXTENDABLE = ("trials", "batches", "best", "best_seeds", "best_seed_offset", "compare_with", "description")
"""``[search]`` keys a resumed search may change (more trials, another rerun); any other change is refused."""

EXAMPLES = "examples"
"""The example specifications shipped in ``aero_jax/tune/examples/`` (found by name)."""


def examples_dir():
    return resources.files("aero_jax.tune") / EXAMPLES


def available_examples() -> list[str]:
    return sorted(p.name[:-5] for p in examples_dir().iterdir() if p.name.endswith(".toml"))


def resolve(name_or_path: str):
    """A path to a spec file, or the name of an example (``baseline``)."""
    return resolve_named_toml(name_or_path, examples_dir(), "search")


@dataclasses.dataclass(frozen=True)
class Param:
    """One dimension of the space: a float range (``low``/``high``, ``log``) or ``choices``."""

    name: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: tuple | None = None

    @property
    def static(self) -> bool:
        return self.name in ppo_lib.STATIC_FIELDS

    def distribution(self):
        """The Optuna distribution; a list choice (``hidden``) is its JSON text (Optuna's
        categorical choices are scalars)."""
        import optuna

        if self.choices is not None:
            return optuna.distributions.CategoricalDistribution([encode(c) for c in self.choices])
        return optuna.distributions.FloatDistribution(self.low, self.high, log=self.log)

    def decode(self, value):
        """The PPOConfig value of an Optuna parameter value."""
        return tuple(json.loads(value)) if self.name == "hidden" else value

    def as_dict(self) -> dict:
        if self.choices is not None:
            return {"choices": [list(c) if isinstance(c, tuple) else c for c in self.choices]}
        return {"low": self.low, "high": self.high, "log": self.log}


def encode(choice):
    """A choice as Optuna stores it: a list as its JSON text, a scalar as itself."""
    return json.dumps(list(choice)) if isinstance(choice, (list, tuple)) else choice


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """A checked search specification (:func:`load`)."""

    path: str  # as the messages name it
    name: str
    preset: str
    overrides: dict  # the environment overrides of every trial: the plant file's, then the file's own
    objective: str
    seeds: int
    trials_per_batch: int
    n_batches: int
    sampler: str
    sampler_seed: int
    startup_trials: int
    total_timesteps: int
    eval_freq: int
    chunk_iterations: int
    seed_offset: int
    best: int
    best_seeds: int
    best_seed_offset: int
    ppo: dict  # fixed PPO fields of every trial
    space: tuple  # Param
    description: str = ""
    plant_file: str | None = None
    compare_with: str | None = None
    """A preset best.toml trains untuned beside the best trials, as their reference (the paper's z)."""
    record: dict = dataclasses.field(default_factory=dict)
    """What determines the search (the file's tables, the plant file's values): ``search.json``."""

    @property
    def n_trials(self) -> int:
        return self.n_batches * self.trials_per_batch

    @property
    def runs_per_batch(self) -> int:
        return self.trials_per_batch * self.seeds

    @property
    def static_params(self) -> tuple:
        return tuple(p for p in self.space if p.static)

    @property
    def traced_params(self) -> tuple:
        return tuple(p for p in self.space if not p.static)

    def param(self, name: str) -> Param:
        return next(p for p in self.space if p.name == name)

    def distributions(self) -> dict:
        return {p.name: p.distribution() for p in self.space}

    def check_formulation(self) -> None:
        """Build the trials' environment once (the overrides' fields and values). Makes JAX
        arrays, so the CLI calls it after it has set the host device count."""
        from aero_jax.task import env as env_lib

        env_lib.make_params(self.preset, where=f"{self.path}: [search] overrides"
                            + (f" with plant {self.plant_file}" if self.plant_file else ""), **self.overrides)


def _check_types(where: str, table: dict, schema: dict) -> None:
    for key, value in table.items():
        if key not in schema:
            raise ConfigError(f"{where}: unknown key {key!r}; valid keys: {', '.join(sorted(schema))}")
        want = schema[key]
        if not isinstance(value, want) or isinstance(value, bool):
            raise ConfigError(f"{where}: {key} = {value!r} must be of type {want.__name__}")


def _param(name: str, table, where: str) -> Param:
    """One checked ``[space.NAME]`` table."""
    w = f"{where}: [space.{name}]"
    if name not in SEARCHABLE:
        why = ("the budget is a [search] key" if name in BUDGET_KEYS else
               "a performance setting, not one of PPO's" if name in ppo_lib.FIELDS else "unknown PPO field")
        raise ConfigError(f"{w}: {name} is not searchable ({why}); searchable fields: {', '.join(SEARCHABLE)}")
    if not isinstance(table, dict):
        raise ConfigError(f"{w}: must be a table with low/high (and log) or choices")
    unknown = sorted(set(table) - _SPACE_KEYS)
    if unknown:
        raise ConfigError(f"{w}: unknown key {unknown[0]!r}; valid keys: {', '.join(sorted(_SPACE_KEYS))}")
    if "choices" in table:
        if set(table) - {"choices"}:
            raise ConfigError(f"{w}: give choices, or low/high (and log), not both")
        choices = table["choices"]
        if not isinstance(choices, list) or not choices:
            raise ConfigError(f"{w}: choices = {choices!r} must be a non-empty list")
        if name == "hidden":
            checked = [PPOConfig.from_defaults(where=f"{w} choices", hidden=c).hidden for c in choices]
        else:
            checked = [check_value(PPOConfig, name, c, f"{w} choices") for c in choices]
        if len(set(checked)) != len(checked):
            raise ConfigError(f"{w}: choices = {choices!r} holds a value twice")
        return Param(name, choices=tuple(checked))
    if name in ppo_lib.STATIC_FIELDS:
        raise ConfigError(f"{w}: {name} is static (each value compiles a program of its own): give "
                          f"choices = [...], not low/high")
    for key in ("low", "high"):
        if key not in table:
            raise ConfigError(f"{w}: missing key {key!r} (or give choices = [...])")
        if not is_number(table[key]):
            raise ConfigError(f"{w}: {key} = {table[key]!r} must be a number")
    log = table.get("log", False)
    if not isinstance(log, bool):
        raise ConfigError(f"{w}: log = {log!r} must be true or false")
    low = check_value(PPOConfig, name, table["low"], f"{w} low")
    high = check_value(PPOConfig, name, table["high"], f"{w} high")
    if not math.isfinite(low) or not math.isfinite(high):
        raise ConfigError(f"{w}: low and high must be finite, got [{low:g}, {high:g}]")
    if not low < high:
        raise ConfigError(f"{w}: low = {low:g} must be below high = {high:g} (one value: set it in [ppo])")
    if log and low <= 0:
        raise ConfigError(f"{w}: log = true needs low > 0, got low = {low:g}")
    return Param(name, low=low, high=high, log=log)


def _static_combinations(spec_path: str, fixed: dict, static: tuple, budget: dict) -> None:
    """Every combination of the static choices must make a valid PPOConfig with the fixed fields."""
    names = [p.name for p in static]
    for combo in itertools.product(*(p.choices for p in static)):
        values = dict(zip(names, combo))
        shown = ", ".join(f"{k} = {list(v) if isinstance(v, tuple) else v}" for k, v in values.items())
        where = f"{spec_path}: [ppo] and [search] with [space] {shown}" if values else f"{spec_path}: [ppo] and [search]"
        PPOConfig.from_defaults(where=where, **budget, **fixed, **values)


def _search_table(raw: dict, where: str, presets: list[str]) -> dict:
    """The checked ``[search]`` table, with the derived ``n_batches``, ``seed_offset`` and
    ``best_seed_offset``."""
    search = raw.get("search")
    if not search:
        raise ConfigError(f"{where}: needs a [search] table (preset, objective, seeds, trials_per_batch, trials)")
    _check_types(f"{where}: [search]", search, _SEARCH_KEYS)
    for key in _POSITIVE:
        if key in search and search[key] < 1:
            raise ConfigError(f"{where}: [search] {key} = {search[key]} must be >= 1")
    for key in ("preset", "objective", "seeds", "trials_per_batch"):
        if key not in search:
            raise ConfigError(f"{where}: [search] missing key {key!r}")
    if search["preset"] not in presets:
        raise ConfigError(f"{where}: [search] preset {search['preset']!r} unknown; valid presets: {', '.join(presets)}")
    compare_with = search.get("compare_with")
    if compare_with is not None and (compare_with not in presets or compare_with == search["preset"]):
        why = "is the searched preset itself" if compare_with == search["preset"] else "unknown"
        raise ConfigError(f"{where}: [search] compare_with {compare_with!r} {why}; valid presets: "
                          f"{', '.join(p for p in presets if p != search['preset'])}")
    if search["objective"] not in OBJECTIVES:
        raise ConfigError(f"{where}: [search] objective {search['objective']!r} unknown; valid objectives: "
                          f"{', '.join(OBJECTIVES)}")
    sampler = search.get("sampler", "tpe")
    if sampler not in SAMPLERS:
        raise ConfigError(f"{where}: [search] sampler {sampler!r} unknown; valid samplers: {', '.join(SAMPLERS)}")
    k = search["trials_per_batch"]
    if ("trials" in search) == ("batches" in search):
        raise ConfigError(f"{where}: [search] give trials (a multiple of trials_per_batch = {k}) or batches, "
                          f"{'not both' if 'trials' in search else 'one of them'}")
    if "trials" in search and search["trials"] % k:
        lo = search["trials"] // k * k
        raise ConfigError(f"{where}: [search] trials = {search['trials']} does not fill the last batch of "
                          f"trials_per_batch = {k}: give {lo or k} or {lo + k}")
    n_batches = search["batches"] if "batches" in search else search["trials"] // k
    for key in ("sampler_seed", "startup_trials"):
        if search.get(key, 0) < 0:
            raise ConfigError(f"{where}: [search] {key} = {search[key]} must be >= 0")
    seeds = search["seeds"]
    seed_offset = search.get("seed_offset", 0)
    best_seed_offset = search.get("best_seed_offset", seed_offset + seeds)
    for key, value in (("seed_offset", seed_offset), ("best_seed_offset", best_seed_offset)):
        if not 0 <= value <= SEED_OFFSET_MAX:
            raise ConfigError(f"{where}: [search] {key} = {value} is outside its valid range [0, {SEED_OFFSET_MAX}]")

    return {**search, "n_batches": n_batches, "seed_offset": seed_offset, "best_seed_offset": best_seed_offset,
            "sampler": sampler}


def _fixed_and_space(raw: dict, where: str, search: dict):
    """The fixed ``[ppo]`` settings, the search space and the budget, every static combination
    a valid PPOConfig."""
    fixed = dict(raw.get("ppo", {}))
    for key in BUDGET_KEYS:
        if key in fixed:
            raise ConfigError(f"{where}: [ppo] {key}: set it in [search] (it is the search's budget)")
    PPOConfig.from_defaults(where=f"{where}: [ppo]", **fixed)
    fixed = {k: list(v) if k == "hidden" else v for k, v in fixed.items()}

    space_raw = raw.get("space", {})
    if not space_raw:
        raise ConfigError(f"{where}: needs at least one [space.FIELD] table; searchable fields: {', '.join(SEARCHABLE)}")
    space = tuple(_param(name, table, where) for name, table in space_raw.items())
    both = [p.name for p in space if p.name in fixed]
    if both:
        raise ConfigError(f"{where}: [ppo] {both[0]} is also in [space.{both[0]}]: give it in one of them")
    budget = {"total_timesteps": search.get("total_timesteps", 1_000_000), "eval_freq": search.get("eval_freq", 10_000)}
    _static_combinations(where, fixed, tuple(p for p in space if p.static), budget)

    return fixed, space, budget


def _plant(search: dict, path: Path, where: str, env_lib) -> tuple[dict, dict]:
    """``(overrides with the plant file's values first, the plant file's values)``."""
    overrides = dict(search.get("overrides", {}))
    plant_file, plant_values = search.get("plant"), {}
    if plant_file is not None:
        base = Path(str(path)).parent
        plant_path = Path(plant_file) if Path(plant_file).is_absolute() else base / plant_file
        try:
            plant_values = env_lib.read_plant_overrides(plant_path)
        except ConfigError as err:
            raise ConfigError(f"{where}: [search] plant: {err}") from None
        twice = sorted(set(plant_values) & set(overrides))
        if twice:
            raise ConfigError(f"{where}: [search] overrides set {twice[0]}, which the plant file {plant_file} sets too")
    return {**plant_values, **overrides}, plant_values


def load(name_or_path: str) -> TuneSpec:
    """Parse and check a search file (everything but the environment's values, which
    :meth:`TuneSpec.check_formulation` checks: that needs JAX's backend)."""
    from aero_jax.task import env as env_lib

    path = resolve(name_or_path)
    packaged = Path(str(path)).resolve().parent == Path(str(examples_dir())).resolve()
    where = f"aero_jax/tune/{EXAMPLES}/{path.name}" if packaged else str(path)  # no machine's paths
    raw = read_toml(path)
    for key in raw:
        if key not in _TOP_TABLES:
            raise ConfigError(f"{where}: unknown table [{key}]; valid tables: {', '.join(_TOP_TABLES)}")
        if not isinstance(raw[key], dict):
            raise ConfigError(f"{where}: [{key}] must be a table")
    presets = env_lib.preset_names()
    search = _search_table(raw, where, presets)
    seeds, k, n_batches = search["seeds"], search["trials_per_batch"], search["n_batches"]
    seed_offset, best_seed_offset, sampler = search["seed_offset"], search["best_seed_offset"], search["sampler"]
    compare_with, plant_file = search.get("compare_with"), search.get("plant")
    fixed, space, budget = _fixed_and_space(raw, where, search)
    overrides, plant_values = _plant(search, path, where, env_lib)
    record = json.loads(json.dumps({**raw, "plant_values": plant_values}, default=str))
    return TuneSpec(
        path=where, name=path.name[:-5] if path.name.endswith(".toml") else path.name, preset=search["preset"],
        overrides=overrides, objective=search["objective"], seeds=seeds, trials_per_batch=k,
        n_batches=n_batches, sampler=sampler, sampler_seed=search.get("sampler_seed", 0),
        startup_trials=search.get("startup_trials", 10), total_timesteps=budget["total_timesteps"],
        eval_freq=budget["eval_freq"], chunk_iterations=search.get("chunk_iterations", 10), seed_offset=seed_offset,
        best=search.get("best", 3), best_seeds=search.get("best_seeds", 10), best_seed_offset=best_seed_offset,
        ppo=fixed, space=space, description=search.get("description", ""), plant_file=plant_file,
        compare_with=compare_with, record=record,
    )


def arm_name(spec: TuneSpec, number: int) -> str:
    """A trial's arm: the preset first, so the sweep's figures group it with its formulation."""
    return f"{spec.preset}.trial_{number:04d}"


def differences(old: dict, new: dict) -> list[str]:
    """What differs between two :attr:`TuneSpec.record` s, less :data:`EXTENDABLE`, in words."""
    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            if prefix == "" and k == "search":
                v = {kk: vv for kk, vv in v.items() if kk not in EXTENDABLE}
            if isinstance(v, dict):
                out.update(flat(v, f"{prefix}{k}."))
            else:
                out[f"{prefix}{k}"] = v
        return out

    a, b = flat(old), flat(new)
    return [f"{k}: {a.get(k, '<absent>')!r} -> {b.get(k, '<absent>')!r}" for k in sorted(set(a) | set(b))
            if a.get(k, "<absent>") != b.get(k, "<absent>")]


# --------------------------------------------------------------------------------------
# TOML text (the batch sweep files and best.toml)
# --------------------------------------------------------------------------------------

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def toml_key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else json.dumps(key)


def toml_value(v) -> str:
    """A value as TOML (the types a sweep file holds)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + " }" if v else "{}"
    if hasattr(v, "item"):  # a numpy scalar
        return toml_value(v.item())
    raise TypeError(f"no TOML for {type(v).__name__} {v!r}")
