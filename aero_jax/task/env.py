"""The functional Aero 2 pitch environment: ``make_params``, ``reset``, ``step``.

gymnax-style: the state and the parameters are two immutable pytrees and the functions are
pure, so they sit inside ``jit``, ``vmap`` and ``lax.scan``::

    from aero_jax.task import env
    params = env.make_params("new_setting", normalize_action=False)
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

``action`` is a scalar (shape ``()``) in the formulation's action units (volts, or [-1, 1]
when normalised) and is clipped to its Box. The observation ``(theta, theta - theta_prev, r)``
has shape ``(3,)``. ``terminated`` is the pitch limit, ``truncated`` the horizon; the
environment resets itself on either, and ``info["final_observation"]`` holds the observation
before the reset (SB3 bootstraps timeouts from it), ``info["voltage"]`` the applied voltage
[V], ``info["theta"]`` the pitch reached [rad], ``info["deviation"]`` its |theta - r| [rad] and
``info["penalty"]`` the std of the normalised voltage over the penalty window.

Parameters of different presets stack with ``jax.tree.map(lambda *x: jnp.stack(x), *params)``
and run through one ``jax.vmap(env.step)``: every knob is an array, none is a code path.

Randomness: ``step`` and ``reset`` draw :func:`noise_dim` uniforms from their key
(:func:`draw_noise`) and hand them to :func:`step_with_noise` / :func:`reset_with_noise`.
Training loops that pre-draw all of a rollout's randomness in one call (much cheaper than
splitting keys each step) call those.

Domain randomisation (:mod:`aero_jax.task.randomization`): params with ``randomization`` set
draw each episode's plant at reset from ``N_RANDOM`` further uniforms, hold it in
``state.plant_params`` and report it as ``info["plant"]``. Without it (``None``, the default)
the state, the noise and the program are those of a fixed plant.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from aero_jax.config import ConfigError, check_value, is_number, load_presets, read_plant_file
from aero_jax.task import formulation as fm
from aero_jax.task import plant
from aero_jax.task import randomization as rnd
from aero_jax.task.formulation import Formulation
from aero_jax.task.plant import Aero2Params, PlantState

__all__ = [
    "NOISE_DIM",
    "EnvParams",
    "EnvState",
    "Formulation",
    "Aero2Params",
    "PlantState",
    "ANGLE_FIELDS",
    "PlantRanges",
    "noise_dim",
    "draw_noise",
    "preset_names",
    "field_names",
    "validate_field",
    "make_params",
    "stack",
    "reset",
    "reset_with_noise",
    "step",
    "step_with_noise",
    "step_no_reset",
]

NOISE_DIM = 4
"""Uniforms per step: target redraw, new target value, reset pitch, reset target (a randomised
environment draws ``N_RANDOM`` more: :func:`noise_dim`)."""
PlantRanges = rnd.PlantRanges


@struct.dataclass
class EnvParams:
    """Everything that defines one environment: the problem formulation and the plant."""

    formulation: Formulation = dataclasses.field(default_factory=Formulation)
    plant: Aero2Params = dataclasses.field(default_factory=Aero2Params)
    randomization: Any = None
    """:class:`PlantRanges` of the plant drawn per episode around ``plant``, or None (a fixed
    plant). ``plant`` stays the nominal one, which the evaluations run on."""


@struct.dataclass
class EnvState:
    """The environment's state. Scalars (a leading batch axis under ``vmap``)."""

    plant: PlantState
    prev_theta: jax.Array
    """Pitch one step ago [rad] (for the per-step velocity of the observation)."""
    target: jax.Array
    """Current target pitch r [rad]."""
    time: jax.Array
    """Steps taken since the last reset [int32]."""
    voltage_history: jax.Array
    """Ring buffer ``[PENALTY_BUFFER]`` of normalised applied voltages V / max_voltage."""
    plant_params: Any = None
    """The episode's :class:`Aero2Params` drawn at reset when the params randomise; else None
    (the step uses ``params.plant``)."""


# --------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------

_FORMULATION_FIELDS = {f.name for f in dataclasses.fields(Formulation)}
_PLANT_FIELDS = {f.name for f in dataclasses.fields(Aero2Params)}
ANGLE_FIELDS = ("target_range", "initial_pitch_range", "pitch_limit", "end_stop", "pitch_scale")
"""Angle fields [rad]; each may also be given in degrees as ``NAME_deg``."""


def field_names() -> list[str]:
    """Every name :func:`make_params` accepts: formulation and plant fields, ``NAME_deg``."""
    return sorted(_FORMULATION_FIELDS | _PLANT_FIELDS) + [a + "_deg" for a in ANGLE_FIELDS]


def preset_names() -> list[str]:
    """Names of the presets in ``configs/presets.toml``."""
    return list(load_presets())


def validate_field(name: str, value: Any, where: str = "make_params") -> Any:
    """Check one override against the range declared beside its field (``config.knob``);
    return it converted (``NAME_deg`` is handled by the caller). Raises ``ConfigError``."""
    if name == "profile":
        try:
            arr = np.asarray(value, np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.ndim != 1 or arr.shape[0] < 1 or not np.isfinite(arr).all():
            raise ConfigError(f"{where}: profile = {value!r} must be a non-empty list of finite angles [rad]")
        return jnp.asarray(arr, jnp.float32)
    cls = Formulation if name in _FORMULATION_FIELDS else Aero2Params
    return check_value(cls, name, value, where)


def read_plant_overrides(plant_file) -> dict:
    """The ``[plant]`` table of a plant-override file, its fields checked to be
    :class:`Aero2Params` fields (the values are checked where they are applied); the one
    reader of ``--plant FILE.toml``."""
    table = read_plant_file(plant_file)
    unknown = sorted(set(table) - _PLANT_FIELDS)
    if unknown:
        raise ConfigError(
            f"{plant_file}: [plant] unknown field(s) {', '.join(unknown)}; valid fields: "
            f"{', '.join(sorted(_PLANT_FIELDS))}"
        )
    return table


def make_params(
    preset: str = "baseline", where: str = "make_params", plant_file=None, randomize: dict | None = None, **overrides
) -> EnvParams:
    """Parameters of a preset from ``configs/presets.toml`` with field overrides.

    Override names are :class:`Formulation` or :class:`Aero2Params` field names; an angle
    field may be given in degrees as ``NAME_deg`` (``end_stop_deg=60``). ``plant_file`` is a
    plant-override TOML (its ``[plant]`` table, :func:`aero_jax.config.read_plant_file`),
    applied before ``overrides``. ``randomize`` is a ranges table ``{field: {low, high, log,
    factor}}`` (:func:`aero_jax.task.randomization.resolve`, around the resulting plant).
    Raises ``ConfigError`` (a ``ValueError``) for an unknown preset or field (listing the valid
    ones), an out-of-range value or a field given twice.
    """
    presets = load_presets()
    if preset not in presets:
        raise ConfigError(f"{where}: unknown preset {preset!r}; valid presets: {', '.join(presets)}")
    plant_over = {} if plant_file is None else read_plant_overrides(plant_file)
    f_kw, p_kw = {}, {}
    for source, table in (
        (f"configs/presets.toml [{preset}]", presets[preset]),
        (str(plant_file), plant_over),
        (where, overrides),
    ):
        given: dict[str, Any] = {}
        for key, value in table.items():
            name = key
            if key.endswith("_deg") and key[:-4] in ANGLE_FIELDS:
                name = key[:-4]
                if not is_number(value):
                    raise ConfigError(f"{where}: {key} = {value!r} must be a number of degrees")
                value = math.radians(float(value))
            if name in given:
                raise ConfigError(f"{where}: {given[name]} and {key} set the same field; give one")
            given[name] = key
            if name in _FORMULATION_FIELDS:
                f_kw[name] = validate_field(name, value, where if table is overrides else source)
            elif name in _PLANT_FIELDS:
                p_kw[name] = validate_field(name, value, where if table is overrides else source)
            else:
                raise ConfigError(f"{where}: unknown field {key!r}; valid fields: {', '.join(field_names())}")
    params = EnvParams(formulation=Formulation(**f_kw), plant=Aero2Params(**p_kw))
    _check_consistency(params, where)
    if randomize:
        params = dataclasses.replace(params, randomization=rnd.resolve(randomize, params.plant, f"{where}: randomize"))
    return params


def _check_consistency(params: EnvParams, where: str) -> None:
    f, p = params.formulation, params.plant
    travel = min(p.end_stop, f.pitch_limit)
    worst = float(np.max(np.abs(np.asarray(f.profile))))
    if worst > travel:
        raise ConfigError(
            f"{where}: profile reaches {math.degrees(worst):.1f} deg, beyond the pitch travel "
            f"(end_stop {math.degrees(p.end_stop):.1f} deg, pitch_limit "
            f"{math.degrees(f.pitch_limit):.1f} deg); profile angles are in rad"
        )
    for name in ("initial_pitch_range", "target_range"):
        if getattr(f, name) > travel:
            raise ConfigError(
                f"{where}: field '{name}' = {math.degrees(getattr(f, name)):.1f} deg lies beyond the "
                f"pitch travel (end_stop {math.degrees(p.end_stop):.1f} deg, pitch_limit "
                f"{math.degrees(f.pitch_limit):.1f} deg); valid range [0, {math.degrees(travel):.1f}] deg"
            )


def stack(params_list) -> Any:
    """Stack pytrees (``EnvParams``, states, ...) along a new leading axis."""
    return jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *params_list)


# --------------------------------------------------------------------------------------
# Reset and step
# --------------------------------------------------------------------------------------


def noise_dim(params: EnvParams) -> int:
    """Uniforms per step or reset of ``params``: ``NOISE_DIM``, plus ``N_RANDOM`` when the plant
    is randomised."""
    return NOISE_DIM + (rnd.N_RANDOM if params.randomization is not None else 0)


def draw_noise(key: jax.Array, params: EnvParams, shape: tuple = ()) -> jax.Array:
    """``[*shape, noise_dim(params)]`` uniforms from ``key``: the first ``NOISE_DIM`` exactly as
    without randomisation (the plant's uniforms come from ``fold_in(key, 1)``, so a fixed-plant
    run draws the numbers it always drew)."""
    noise = jax.random.uniform(key, (*shape, NOISE_DIM))
    if params.randomization is None:
        return noise
    plant_u = jax.random.uniform(jax.random.fold_in(key, 1), (*shape, rnd.N_RANDOM))
    return jnp.concatenate([noise, plant_u], axis=-1)


def reset_with_noise(noise: jax.Array, params: EnvParams):
    """Reset from pre-drawn uniforms ``noise [noise_dim(params)]`` (slots 2, 3; and the plant's
    ``NOISE_DIM:`` when randomised)."""
    f = params.formulation
    drawn = None
    if params.randomization is not None:
        drawn = rnd.draw(params.randomization, params.plant, noise[NOISE_DIM : NOISE_DIM + rnd.N_RANDOM])
    theta0 = jnp.asarray(fm.initial_pitch(f, noise[2]), jnp.float32)
    target0 = jnp.asarray(fm.initial_target(f, noise[3]), jnp.float32)
    state = EnvState(
        plant=PlantState.at_rest(theta0),
        prev_theta=theta0,
        target=target0,
        time=jnp.zeros((), jnp.int32),
        voltage_history=jnp.zeros((fm.PENALTY_BUFFER,), jnp.float32),
        plant_params=drawn,
    )
    return fm.observe(f, theta0, theta0, target0), state


def reset(key: jax.Array, params: EnvParams):
    """``obs [3], state``: a new episode (initial pitch and target per the formulation)."""
    return reset_with_noise(draw_noise(key, params), params)


def step_no_reset(noise: jax.Array, state: EnvState, action, params: EnvParams):
    """:func:`step_with_noise` without the automatic reset: ``obs`` and ``state`` are those the
    step reached even when the episode ends (for hosts that reset themselves: gymnasium)."""
    f = params.formulation
    voltage = fm.action_to_voltage(f, action)
    plant_params = params.plant if state.plant_params is None else state.plant_params
    new_plant = plant.step(plant_params, state.plant, voltage)
    theta = new_plant.theta

    history = fm.push_voltage(state.voltage_history, state.time, voltage / f.max_voltage)
    penalty = fm.penalty_std(f, history, state.time)
    terminated = jnp.abs(theta) >= f.pitch_limit
    # The reward pairs the pitch reached with the target the agent was shown when it acted.
    deviation = jnp.abs(theta - state.target)
    rew = fm.reward(f, theta, state.target, penalty, terminated, f.episode_steps - state.time)

    time = state.time + 1
    truncated = (time >= f.episode_steps) & ~terminated
    target = fm.next_target(f, state.target, time, noise[0], noise[1])
    next_obs = fm.observe(f, theta, state.plant.theta, target)
    next_state = EnvState(
        plant=new_plant,
        prev_theta=state.plant.theta,
        target=target,
        time=time,
        voltage_history=history,
        plant_params=state.plant_params,
    )
    info = {"voltage": voltage, "theta": theta, "deviation": deviation, "penalty": penalty}
    if state.plant_params is not None:
        info["plant"] = state.plant_params  # the plant this step ran on (drawn at its episode's reset)
    return next_obs, next_state, rew.astype(jnp.float32), terminated, truncated, info


def step_with_noise(noise: jax.Array, state: EnvState, action, params: EnvParams):
    """:func:`step` with its randomness given as pre-drawn uniforms ``noise [noise_dim(params)]``."""
    next_obs, next_state, rew, terminated, truncated, info = step_no_reset(noise, state, action, params)
    done = terminated | truncated
    reset_obs, reset_state = reset_with_noise(noise, params)
    obs = jnp.where(done, reset_obs, next_obs)
    state = jax.tree.map(lambda r, n: jnp.where(done, r, n), reset_state, next_state)
    return obs, state, rew, terminated, truncated, {"final_observation": next_obs, **info}


def step(key: jax.Array, state: EnvState, action, params: EnvParams):
    """``obs, state, reward, terminated, truncated, info`` after applying ``action`` for 0.1 s."""
    return step_with_noise(draw_noise(key, params), state, action, params)
