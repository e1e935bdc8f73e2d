"""A search's specification: the TOML file of ``python -m aero_jax.tune SPEC.toml``.

Everything is checked here, before anything compiles: each wrong key, value, range or
combination is one :class:`aero_jax.config.ConfigError` naming the file and the key. Format
(``aero_jax/tune/examples/*.toml``)::

    [search]
    description = "can tuning rescue the Baseline?"
    preset = "baseline"            # the formulation: a preset of configs/presets.toml ...
    overrides = { dead_zone = 1.0 }  # ... with overrides, as a sweep arm's
    plant = "identified_plant.toml"  # optional: a plant file ([plant] table), relative to this file
    objective = "final_deviation"  # or "steps_to_4", "auc", "voltage", "robust_deviation", "generalization",
                                   # minimised; or several: objectives = ["final_deviation", "voltage"]
    robust_plants = [{ thrust_scale = 0.7 }, { dead_zone = 2.0 }]  # robust_deviation's plants
    pareto_reference = "results/reference/ablations"  # a finished study drawn on pareto.png (found as --policy is)
    seeds = 3                      # S: seeds per trial; the objective is their mean
    trials_per_batch = 16          # K: a batch's K x S runs train as one compiled program
    trials = 64                    # a multiple of K (or: batches = 4)
    sampler = "tpe"                # or "random", "nsga2" (NSGA-II; population = K by default)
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

    [space.action_penalty]         # a formulation or plant field (traced: one program)
    low = 0.0
    high = 1.0

    [space.normalize_observation]  # a bool: choices
    choices = [true, false]

    [space.target_range_deg]       # an angle in degrees (NAME_deg), an int field as an int range
    low = 10.0
    high = 60.0

The searchable fields are ``PPOConfig``'s traced fields (``ppo.TRACED_FIELDS``: per-run inputs of
one program), the static :data:`SEARCHABLE_STATIC`, and every traced field of the formulation
and the plant (:data:`ENV_SEARCHABLE`: Table 1's knobs and the plant's constants, per-arm
overrides of one program); every value must lie in the field's declared range (as
``make_params`` checks it), and every combination of static choices must make a valid ``PPOConfig``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from importlib import resources
from pathlib import Path

from aero_jax.config import ConfigError, check_keys, check_value, is_number, read_toml, resolve_named_toml
from aero_jax.learner import ppo as ppo_lib
from aero_jax.learner.ppo import PPOConfig
from aero_jax.store.references import resolve_reference
from aero_jax.sweep.spec import SEED_OFFSET_MAX
from aero_jax.task.formulation import Formulation
from aero_jax.task.plant import Aero2Params

OBJECTIVES = {
    "final_deviation": "mean |theta - r| [deg] of the last evaluation (Table 2's deviation column)",
    "voltage": "mean |V| [V] of the last evaluation (Table 2's voltage column)",
    "steps_to_4": "env steps to the first evaluation at or under 4 deg; a run that never gets there "
    "counts the steps per run + 1 (trials.csv writes 'never' for it)",
    "auc": "mean deviation [deg] over every evaluation of the run (the area under the evaluation curve)",
    "robust_deviation": "median over [search] robust_plants of the final policy's deviation [deg] on the "
    "80 s profile (each plant the arm's nominal one with those fields replaced)",
    "generalization": "the final policy's mean deviation [deg] over the 20 seeded random target profiles "
    "(the study's random-profiles column): targets a formulation without random targets never trained on",
}
"""The objectives, by name; each is per run, averaged over a trial's seeds, and minimised."""
SAMPLERS = ("tpe", "random", "nsga2")
SEARCHABLE_STATIC = ("n_steps", "batch_size", "n_epochs", "hidden")
"""The static PPO fields a space may search (choices only: each value is a program of its own)."""
_NOT_SEARCHABLE_ENV = {
    "profile": "the evaluation profile (an array), not a knob",
    "dt": "the controller's sample time: the evaluation's time base",
    "substeps": "static (the plant's loop length): each value would compile a program of its own",
}
ENV_SEARCHABLE = tuple(
    f.name for cls in (Formulation, Aero2Params) for f in dataclasses.fields(cls) if f.name not in _NOT_SEARCHABLE_ENV
)
"""The formulation's and the plant's fields a space may search: every traced knob (a per-arm
override of one program) but those of :data:`_NOT_SEARCHABLE_ENV`; an angle also as ``NAME_deg``."""
_ANGLES = ("target_range", "initial_pitch_range", "pitch_limit", "end_stop", "pitch_scale")
SEARCHABLE = tuple(ppo_lib.TRACED_FIELDS) + SEARCHABLE_STATIC + ENV_SEARCHABLE + tuple(a + "_deg" for a in _ANGLES)
BUDGET_KEYS = ("total_timesteps", "eval_freq")

_SEARCH_KEYS = {
    "description": str,
    "preset": str,
    "overrides": dict,
    "plant": str,
    "objective": str,
    "objectives": list,
    "robust_plants": list,
    "pareto_reference": str,
    "pareto_reference_arms": list,
    "population": int,
    "seeds": int,
    "trials_per_batch": int,
    "trials": int,
    "batches": int,
    "sampler": str,
    "sampler_seed": int,
    "startup_trials": int,
    "total_timesteps": int,
    "eval_freq": int,
    "chunk_iterations": int,
    "seed_offset": int,
    "best": int,
    "best_seeds": int,
    "best_seed_offset": int,
    "compare_with": str,
}
_POSITIVE = (
    "seeds",
    "trials_per_batch",
    "trials",
    "batches",
    "total_timesteps",
    "eval_freq",
    "chunk_iterations",
    "best",
    "best_seeds",
    "population",
)
_TOP_TABLES = ("search", "ppo", "space")
_SPACE_KEYS = {"low": object, "high": object, "log": object, "choices": object}  # values checked in _param
EXTENDABLE = (
    "trials",
    "batches",
    "best",
    "best_seeds",
    "best_seed_offset",
    "compare_with",
    "description",
    "pareto_reference",
    "pareto_reference_arms",
)
"""``[search]`` keys a resumed search may change (more trials, another rerun); any other change is refused."""

EXAMPLES = "examples"
"""The example specifications shipped in ``aero_jax/tune/examples/`` (found by name)."""


def _examples_dir():
    return resources.files("aero_jax.tune") / EXAMPLES


def available_examples() -> list[str]:
    return sorted(p.name[:-5] for p in _examples_dir().iterdir() if p.name.endswith(".toml"))


def resolve(name_or_path: str):
    """A path to a spec file, or the name of an example (``baseline``)."""
    return resolve_named_toml(name_or_path, _examples_dir(), "search")


@dataclasses.dataclass(frozen=True)
class Param:
    """One dimension of the space: a float range (``low``/``high``, ``log``) or ``choices``."""

    name: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: tuple | None = None
    integer: bool = False
    """An integer range (an int field: ``episode_steps``, ``penalty_window``...)."""

    @property
    def static(self) -> bool:
        return self.name in ppo_lib.STATIC_FIELDS

    @property
    def env(self) -> bool:
        """A formulation or plant field: an override of the trial's arm, not a PPO setting."""
        return self.name not in ppo_lib.FIELDS

    def distribution(self):
        """The Optuna distribution; a list choice (``hidden``) is its JSON text (Optuna's
        categorical choices are scalars)."""
        import optuna

        if self.choices is not None:
            return optuna.distributions.CategoricalDistribution([encode(c) for c in self.choices])
        if self.integer:
            return optuna.distributions.IntDistribution(int(self.low), int(self.high), log=self.log)
        return optuna.distributions.FloatDistribution(self.low, self.high, log=self.log)

    def decode(self, value):
        """The PPOConfig value of an Optuna parameter value."""
        return tuple(json.loads(value)) if self.name == "hidden" else value

    def as_dict(self) -> dict:
        if self.choices is not None:
            return {"choices": [list(c) if isinstance(c, tuple) else c for c in self.choices]}
        return {"low": self.low, "high": self.high, "log": self.log, **({"integer": True} if self.integer else {})}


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
    objectives: tuple  # names of OBJECTIVES, each minimised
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
    robust_plants: tuple = ()
    """robust_deviation's plants: ``{plant field: value}`` each, replacing the arm's nominal ones."""
    population: int = 1
    """NSGA-II's population (default: trials_per_batch, one batch a generation)."""
    pareto_reference: str | None = None
    """A finished study (its ``table.csv``) whose arms ``pareto.png`` draws beside the trials."""
    pareto_reference_arms: tuple = ()
    """Those of its arms to draw (all when empty)."""

    @property
    def objective(self) -> str:
        """The first objective (the only one of a single-objective search)."""
        return self.objectives[0]

    @property
    def multi(self) -> bool:
        """Several objectives: a Pareto front, not a best trial."""
        return len(self.objectives) > 1

    @property
    def env_params_space(self) -> tuple:
        """The formulation's and plant's fields of the space (per-arm overrides)."""
        return tuple(p for p in self.space if p.env)

    @property
    def ppo_traced_params(self) -> tuple:
        """PPO's traced fields of the space (per-arm PPO settings)."""
        return tuple(p for p in self.space if not p.static and not p.env)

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
        """Build the trials' environment (the overrides' fields and values) at the corners of
        the space's formulation and plant fields: every field at its low, at its high, and each
        alone at either end (a target range beyond a searched end stop is refused here, not after
        compile). Makes JAX arrays, so the CLI calls it after it has set the host device count."""
        from aero_jax.task import env as env_lib

        where = f"{self.path}: [search] overrides" + (f" with plant {self.plant_file}" if self.plant_file else "")
        env_lib.make_params(self.preset, where=where, **self.overrides)
        ends = {p.name: (p.choices if p.choices is not None else (p.low, p.high)) for p in self.env_params_space}
        corners = [{k: v[0] for k, v in ends.items()}, {k: v[-1] for k, v in ends.items()}]
        corners += [{k: v} for k, vs in ends.items() for v in vs]
        for corner in corners if ends else []:
            shown = ", ".join(f"{k} = {v!r}" for k, v in corner.items())
            env_lib.make_params(self.preset, where=f"{self.path}: [space] at {shown}", **self.overrides, **corner)

    def fingerprint(self) -> dict:
        """What else decides the numbers, as the sweep's configuration hash records it: the
        contents of the searched (and compared) presets with the overrides (``AERO_JAX_CONFIGS``
        may point at other presets of the same names) and the numerics (JAX's PRNG, x64, XLA
        flags, CPU features, versions: :func:`aero_jax.sweep.spec.numerics_settings`). A resumed
        search must find it unchanged. Needs JAX's backend (as :meth:`check_formulation`)."""
        from aero_jax.sweep import spec as sweep_spec
        from aero_jax.task import env as env_lib

        presets = [self.preset] + ([self.compare_with] if self.compare_with else [])
        return {
            "env": {p: sweep_spec.env_record(env_lib.make_params(p, **self.overrides)) for p in presets},
            "numerics": sweep_spec.numerics_settings(),
        }


def _field_class(name: str):
    """``(dataclass, field)`` a space's name checks against (``NAME_deg``: the angle field)."""
    field = name[:-4] if name.endswith("_deg") and name[:-4] in _ANGLES else name
    if field in ppo_lib.FIELDS:
        return PPOConfig, field
    return (Formulation if field in {f.name for f in dataclasses.fields(Formulation)} else Aero2Params), field


def _check_one(name: str, value, where: str):
    """One value of ``[space.NAME]`` checked as ``make_params`` / ``PPOConfig`` check it
    (an angle ``NAME_deg`` in degrees, checked in rad); the value in the space's unit."""
    cls, field = _field_class(name)
    if field != name:
        if not is_number(value):
            raise ConfigError(f"{where}: {name} = {value!r} must be a number of degrees")
        rad = check_value(cls, field, math.radians(float(value)), where)
        return float(value) if math.isfinite(rad) else rad
    return check_value(cls, field, value, where)


def _is_bool_field(name: str) -> bool:
    cls, field = _field_class(name)
    return isinstance({f.name: f for f in dataclasses.fields(cls)}[field].default, bool)


def _is_int_field(name: str) -> bool:
    cls, field = _field_class(name)
    rng = {f.name: f for f in dataclasses.fields(cls)}[field].metadata.get("range")
    return bool(rng is not None and rng.integer)


def _param(name: str, table, where: str) -> Param:
    """One checked ``[space.NAME]`` table."""
    w = f"{where}: [space.{name}]"
    if name not in SEARCHABLE:
        why = (
            "the budget is a [search] key"
            if name in BUDGET_KEYS
            else "a performance setting, not one of PPO's"
            if name in ppo_lib.FIELDS
            else _NOT_SEARCHABLE_ENV.get(name, "unknown PPO, formulation or plant field")
        )
        raise ConfigError(f"{w}: {name} is not searchable ({why}); searchable fields: {', '.join(SEARCHABLE)}")
    if not isinstance(table, dict):
        raise ConfigError(f"{w}: must be a table with low/high (and log) or choices")
    check_keys(w, table, _SPACE_KEYS)
    if "choices" in table:
        if set(table) - {"choices"}:
            raise ConfigError(f"{w}: give choices, or low/high (and log), not both")
        choices = table["choices"]
        if not isinstance(choices, list) or not choices:
            raise ConfigError(f"{w}: choices = {choices!r} must be a non-empty list")
        if name == "hidden":
            checked = [PPOConfig.from_defaults(where=f"{w} choices", hidden=c).hidden for c in choices]
        else:
            checked = [_check_one(name, c, f"{w} choices") for c in choices]
        if len(set(checked)) != len(checked):
            raise ConfigError(f"{w}: choices = {choices!r} holds a value twice")
        return Param(name, choices=tuple(checked))
    if name in ppo_lib.STATIC_FIELDS:
        raise ConfigError(
            f"{w}: {name} is static (each value compiles a program of its own): give choices = [...], not low/high"
        )
    if _is_bool_field(name):
        raise ConfigError(f"{w}: {name} is true or false: give choices = [true, false], not low/high")
    integer = _is_int_field(name)
    for key in ("low", "high"):
        if key not in table:
            raise ConfigError(f"{w}: missing key {key!r} (or give choices = [...])")
        if not is_number(table[key]):
            raise ConfigError(f"{w}: {key} = {table[key]!r} must be a number")
    log = table.get("log", False)
    if not isinstance(log, bool):
        raise ConfigError(f"{w}: log = {log!r} must be true or false")
    low = _check_one(name, table["low"], f"{w} low")
    high = _check_one(name, table["high"], f"{w} high")
    if not math.isfinite(low) or not math.isfinite(high):
        raise ConfigError(f"{w}: low and high must be finite, got [{low:g}, {high:g}]")
    if not low < high:
        raise ConfigError(
            f"{w}: low = {low:g} must be below high = {high:g} (one value: set it in "
            f"{'[search] overrides' if name not in ppo_lib.FIELDS else '[ppo]'})"
        )
    if log and low <= 0:
        raise ConfigError(f"{w}: log = true needs low > 0, got low = {low:g}")
    return Param(name, low=low, high=high, log=log, integer=integer)


def _static_combinations(spec_path: str, fixed: dict, static: tuple, budget: dict) -> None:
    """Every combination of the static choices must make a valid PPOConfig with the fixed fields."""
    names = [p.name for p in static]
    for combo in itertools.product(*(p.choices for p in static)):
        values = dict(zip(names, combo))
        shown = ", ".join(f"{k} = {list(v) if isinstance(v, tuple) else v}" for k, v in values.items())
        where = (
            f"{spec_path}: [ppo] and [search] with [space] {shown}" if values else f"{spec_path}: [ppo] and [search]"
        )
        PPOConfig.from_defaults(where=where, **budget, **fixed, **values)


def _search_table(raw: dict, where: str, presets: list[str]) -> dict:
    """The checked ``[search]`` table, with the derived ``n_batches``, ``seed_offset`` and
    ``best_seed_offset``."""
    search = raw.get("search")
    if not search:
        raise ConfigError(f"{where}: needs a [search] table (preset, objective, seeds, trials_per_batch, trials)")
    check_keys(f"{where}: [search]", search, _SEARCH_KEYS)
    for key in _POSITIVE:
        if key in search and search[key] < 1:
            raise ConfigError(f"{where}: [search] {key} = {search[key]} must be >= 1")
    for key in ("preset", "seeds", "trials_per_batch"):
        if key not in search:
            raise ConfigError(f"{where}: [search] missing key {key!r}")
    objectives = _objectives(search, where)
    if search["preset"] not in presets:
        raise ConfigError(f"{where}: [search] preset {search['preset']!r} unknown; valid presets: {', '.join(presets)}")
    compare_with = search.get("compare_with")
    if compare_with is not None and (compare_with not in presets or compare_with == search["preset"]):
        why = "is the searched preset itself" if compare_with == search["preset"] else "unknown"
        raise ConfigError(
            f"{where}: [search] compare_with {compare_with!r} {why}; valid presets: "
            f"{', '.join(p for p in presets if p != search['preset'])}"
        )
    sampler = search.get("sampler", "tpe")
    if sampler not in SAMPLERS:
        raise ConfigError(f"{where}: [search] sampler {sampler!r} unknown; valid samplers: {', '.join(SAMPLERS)}")
    k = search["trials_per_batch"]
    if ("trials" in search) == ("batches" in search):
        raise ConfigError(
            f"{where}: [search] give trials (a multiple of trials_per_batch = {k}) or batches, "
            f"{'not both' if 'trials' in search else 'one of them'}"
        )
    if "trials" in search and search["trials"] % k:
        lo = search["trials"] // k * k
        raise ConfigError(
            f"{where}: [search] trials = {search['trials']} does not fill the last batch of "
            f"trials_per_batch = {k}: give {lo or k} or {lo + k}"
        )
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

    if "population" in search and sampler != "nsga2":
        raise ConfigError(f"{where}: [search] population is NSGA-II's (sampler = \"nsga2\"), not {sampler}'s")
    return {
        **search,
        "n_batches": n_batches,
        "seed_offset": seed_offset,
        "best_seed_offset": best_seed_offset,
        "sampler": sampler,
        "objectives": objectives,
        "robust_plants": _robust_plants(search, objectives, where),
    }


def _objectives(search: dict, where: str) -> tuple[str, ...]:
    """``objective = NAME`` or ``objectives = [NAMES]`` (one of them), each known, none twice."""
    if ("objective" in search) == ("objectives" in search):
        raise ConfigError(
            f"{where}: [search] give objective = NAME or objectives = [NAMES], "
            f"{'not both' if 'objective' in search else 'one of them'}; valid objectives: "
            f"{', '.join(OBJECTIVES)}"
        )
    names = [search["objective"]] if "objective" in search else search["objectives"]
    key = "objective" if "objective" in search else "objectives"
    if not names:
        raise ConfigError(
            f"{where}: [search] objectives = [] names no objective; valid objectives: {', '.join(OBJECTIVES)}"
        )
    for name in names:
        if name not in OBJECTIVES:
            raise ConfigError(f"{where}: [search] {key} {name!r} unknown; valid objectives: {', '.join(OBJECTIVES)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"{where}: [search] objectives = {names!r} names an objective twice")
    return tuple(names)


def _robust_plants(search: dict, objectives: tuple, where: str) -> tuple[dict, ...]:
    """``robust_plants``: a non-empty list of tables of plant fields (randomisable ones), each
    value in its field's valid range; needed by, and only with, ``robust_deviation``."""
    from aero_jax.task.randomization import RANDOMIZABLE

    plants = search.get("robust_plants")
    if ("robust_deviation" in objectives) != (plants is not None):
        raise ConfigError(
            f"{where}: [search] "
            + (
                "objective robust_deviation needs robust_plants = [{ FIELD = "
                "VALUE, ... }, ...] (the plants of its median)"
                if plants is None
                else "robust_plants is robust_deviation's: add it to objectives"
            )
        )
    if plants is None:
        return ()
    if not plants or not all(isinstance(p, dict) and p for p in plants):
        raise ConfigError(
            f"{where}: [search] robust_plants must be a non-empty list of non-empty tables "
            f"{{ FIELD = VALUE }} of plant fields: {', '.join(RANDOMIZABLE)}"
        )
    checked = []
    for i, plant in enumerate(plants):
        w = f"{where}: [search] robust_plants[{i}]"
        unknown = sorted(set(plant) - set(RANDOMIZABLE))
        if unknown:
            raise ConfigError(f"{w}: unknown plant field {unknown[0]!r}; valid fields: {', '.join(RANDOMIZABLE)}")
        checked.append({k: check_value(Aero2Params, k, v, w) for k, v in plant.items()})
    return tuple(checked)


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
        raise ConfigError(
            f"{where}: needs at least one [space.FIELD] table; searchable fields: {', '.join(SEARCHABLE)}"
        )
    space = tuple(_param(name, table, where) for name, table in space_raw.items())
    both = [p.name for p in space if p.name in fixed]
    if both:
        raise ConfigError(f"{where}: [ppo] {both[0]} is also in [space.{both[0]}]: give it in one of them")
    fields = [_field_class(p.name)[1] for p in space if p.env]
    if len(set(fields)) != len(fields):
        twice = next(f for f in fields if fields.count(f) > 1)
        raise ConfigError(f"{where}: [space] {twice} is searched twice (as {twice} and {twice}_deg): give one")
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
    packaged = Path(str(path)).resolve().parent == Path(str(_examples_dir())).resolve()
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
    for p in space:
        field = _field_class(p.name)[1]
        given = [k for k in overrides if _field_class(k)[1] == field] if p.env else []
        if given:
            source = "the plant file " + plant_file if given[0] in plant_values else "[search] overrides"
            raise ConfigError(f"{where}: [space.{p.name}] is searched and {source} sets {given[0]}: give it in one")
    reference = search.get("pareto_reference")
    if reference is not None:
        # as the hardware eval's --policy: a committed study is found from any directory
        given, reference = reference, str(resolve_reference(reference, f"{where}: [search] pareto_reference"))
        if not (Path(reference) / "table.csv").is_file():
            raise ConfigError(
                f"{where}: [search] pareto_reference {given!r}: not a finished study (no table.csv there; a "
                f"relative path is looked up under the working directory, then the aero_jax checkout), "
                f"e.g. results/reference/ablations"
            )
    reference_arms = _reference_arms(search, reference, where)
    record = json.loads(json.dumps({**raw, "plant_values": plant_values}, default=str))
    return TuneSpec(
        path=where,
        name=path.name[:-5] if path.name.endswith(".toml") else path.name,
        preset=search["preset"],
        overrides=overrides,
        objectives=search["objectives"],
        seeds=seeds,
        trials_per_batch=k,
        n_batches=n_batches,
        sampler=sampler,
        sampler_seed=search.get("sampler_seed", 0),
        startup_trials=search.get("startup_trials", 10),
        total_timesteps=budget["total_timesteps"],
        eval_freq=budget["eval_freq"],
        chunk_iterations=search.get("chunk_iterations", 10),
        seed_offset=seed_offset,
        best=search.get("best", 3),
        best_seeds=search.get("best_seeds", 10),
        best_seed_offset=best_seed_offset,
        ppo=fixed,
        space=space,
        description=search.get("description", ""),
        plant_file=plant_file,
        compare_with=compare_with,
        record=record,
        robust_plants=search["robust_plants"],
        population=search.get("population", k),
        pareto_reference=reference,
        pareto_reference_arms=reference_arms,
    )


def _reference_arms(search: dict, reference: str | None, where: str) -> tuple[str, ...]:
    """``pareto_reference_arms``: arms of the ``pareto_reference`` study's ``table.csv``."""
    import csv

    arms = search.get("pareto_reference_arms")
    if arms is None:
        return ()
    if reference is None:
        raise ConfigError(f"{where}: [search] pareto_reference_arms needs pareto_reference (the study they are in)")
    with open(Path(reference) / "table.csv", newline="") as fh:
        there = [r.get("arm", "") for r in csv.DictReader(fh)]
    unknown = [a for a in arms if a not in there]
    if unknown or not arms:
        raise ConfigError(
            f"{where}: [search] pareto_reference_arms: {unknown[0] if unknown else '[]'!r} is not an arm "
            f"of {reference}; its arms: {', '.join(there)}"
        )
    return tuple(arms)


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
    return [
        f"{k}: {a.get(k, '<absent>')!r} -> {b.get(k, '<absent>')!r}"
        for k in sorted(set(a) | set(b))
        if a.get(k, "<absent>") != b.get(k, "<absent>")
    ]
