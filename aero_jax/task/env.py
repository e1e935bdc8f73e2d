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

Randomness: ``step`` and ``reset`` draw ``NOISE_DIM`` uniforms from their key and hand them to
:func:`step_with_noise` / :func:`reset_with_noise`. Training loops that pre-draw all of a
rollout's randomness in one call (much cheaper than splitting keys each step) call those.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from aero_jax.task import formulation as fm
from aero_jax.task import plant
from aero_jax.config import load_presets
from aero_jax.task.formulation import Formulation
from aero_jax.task.plant import Aero2Params, PlantState

__all__ = [
    "NOISE_DIM", "EnvParams", "EnvState", "Formulation", "Aero2Params", "PlantState", "ANGLE_FIELDS",
    "preset_names", "validate_field", "make_params", "stack",
    "reset", "reset_with_noise", "step", "step_with_noise", "step_no_reset",
]

NOISE_DIM = 4
"""Uniforms per step: target redraw, new target value, reset pitch, reset target."""


@struct.dataclass
class EnvParams:
    """Everything that defines one environment: the problem formulation and the plant."""

    formulation: Formulation = dataclasses.field(default_factory=Formulation)
    plant: Aero2Params = dataclasses.field(default_factory=Aero2Params)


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


# --------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------

_FORMULATION_FIELDS = {f.name for f in dataclasses.fields(Formulation)}
_PLANT_FIELDS = {f.name for f in dataclasses.fields(Aero2Params)}
ANGLE_FIELDS = ("target_range", "initial_pitch_range", "pitch_limit", "end_stop", "pitch_scale")
"""Angle fields [rad]; each may also be given in degrees as ``NAME_deg``."""

# Valid ranges: (low, high, low_inclusive, high_inclusive).
_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "episode_steps": (1, 2**31 - 1, True, True),
    "action_penalty": (0.0, math.inf, True, False),
    "max_voltage": (0.0, 24.0, False, True),
    "pitch_scale": (0.0, math.inf, False, False),
    "velocity_scale": (0.0, math.inf, False, False),
    "target_redraw_prob": (0.0, 1.0, True, True),
    "target_range": (0.0, math.pi / 2, True, False),
    "initial_pitch_range": (0.0, math.pi / 2, True, False),
    "penalty_window": (1, fm.PENALTY_BUFFER, True, True),
    "pitch_limit": (0.0, math.inf, False, True),
    "profile_segment_steps": (1, 2**31 - 1, True, True),
    "termination_remaining_cap": (1.0, math.inf, True, True),
    "end_stop": (0.0, math.inf, False, True),
    "restitution": (0.0, 1.0, True, True),
    "reverse_thrust_ratio": (0.0, math.inf, True, False),
    "dt": (0.0, math.inf, False, False),
    "substeps": (1, 1000, True, True),
    "Jp": (0.0, math.inf, False, False),
    "Jr": (0.0, math.inf, False, False),
    "Jprop": (0.0, math.inf, True, False),
    "Jhub": (0.0, math.inf, True, False),
    "Rm": (0.0, math.inf, False, False),
}
_INT_FIELDS = ("episode_steps", "penalty_window", "profile_segment_steps", "substeps")
_BOOL_FIELDS = tuple(
    f.name for f in dataclasses.fields(Formulation) if f.type in ("bool", bool)
)


def preset_names() -> list[str]:
    """Names of the presets in ``configs/presets.toml``."""
    return list(load_presets())


def _describe_range(lo, hi, lo_inc, hi_inc) -> str:
    return f"{'[' if lo_inc else '('}{lo:g}, {hi:g}{']' if hi_inc else ')'}"


def validate_field(name: str, value: Any, where: str = "make_params") -> Any:
    """Check one override; return it converted (``NAME_deg`` handled by the caller).

    Raises ``ValueError`` naming the field and its valid range or type.
    """
    if name in _BOOL_FIELDS:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: field '{name}' must be true or false, got {value!r}")
        return value
    if name == "profile":
        arr = jnp.asarray(value, jnp.float32)
        if arr.ndim != 1 or arr.shape[0] < 1 or not bool(jnp.all(jnp.isfinite(arr))):
            raise ValueError(f"{where}: field 'profile' must be a non-empty 1-D list of finite angles [rad]")
        return arr
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where}: field '{name}' must be a number, got {value!r}")
    if name in _INT_FIELDS:
        if float(value) != int(value):
            raise ValueError(f"{where}: field '{name}' must be an integer, got {value!r}")
        value = int(value)
    elif not math.isfinite(value) and name not in ("termination_remaining_cap", "end_stop"):
        raise ValueError(f"{where}: field '{name}' must be finite, got {value!r}")
    if name in _RANGES:
        lo, hi, lo_inc, hi_inc = _RANGES[name]
        ok = (value >= lo if lo_inc else value > lo) and (value <= hi if hi_inc else value < hi)
        if not ok:
            raise ValueError(
                f"{where}: field '{name}' = {value!r} is outside its valid range "
                f"{_describe_range(lo, hi, lo_inc, hi_inc)}"
            )
    return value


def make_params(preset: str = "baseline", where: str = "make_params", **overrides) -> EnvParams:
    """Parameters of a preset from ``configs/presets.toml`` with field overrides.

    Override names are :class:`Formulation` or :class:`Aero2Params` field names; an angle
    field may be given in degrees as ``NAME_deg`` (``end_stop_deg=60``). Raises ``ValueError``
    for an unknown preset or field (listing the valid ones) or an out-of-range value.
    """
    presets = load_presets()
    if preset not in presets:
        raise ValueError(f"{where}: unknown preset {preset!r}; valid presets: {', '.join(presets)}")
    merged = {**presets[preset], **overrides}
    f_kw, p_kw = {}, {}
    for key, value in merged.items():
        name = key
        if key.endswith("_deg") and key[:-4] in ANGLE_FIELDS:
            name = key[:-4]
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{where}: field '{key}' must be a number of degrees, got {value!r}")
            value = math.radians(value)
        if name in _FORMULATION_FIELDS:
            f_kw[name] = validate_field(name, value, where)
        elif name in _PLANT_FIELDS:
            p_kw[name] = validate_field(name, value, where)
        else:
            valid = sorted(_FORMULATION_FIELDS | _PLANT_FIELDS) + [a + "_deg" for a in ANGLE_FIELDS]
            raise ValueError(f"{where}: unknown field {key!r}; valid fields: {', '.join(valid)}")
    params = EnvParams(formulation=Formulation(**f_kw), plant=Aero2Params(**p_kw))
    _check_consistency(params, where)
    return params


def _check_consistency(params: EnvParams, where: str) -> None:
    f, p = params.formulation, params.plant
    travel = min(p.end_stop, f.pitch_limit)
    for name in ("initial_pitch_range", "target_range"):
        if getattr(f, name) > travel:
            raise ValueError(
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


def reset_with_noise(noise: jax.Array, params: EnvParams):
    """Reset from pre-drawn uniforms ``noise [NOISE_DIM]`` (slots 2, 3 are used)."""
    f = params.formulation
    theta0 = jnp.asarray(fm.initial_pitch(f, noise[2]), jnp.float32)
    target0 = jnp.asarray(fm.initial_target(f, noise[3]), jnp.float32)
    state = EnvState(
        plant=PlantState.at_rest(theta0),
        prev_theta=theta0,
        target=target0,
        time=jnp.zeros((), jnp.int32),
        voltage_history=jnp.zeros((fm.PENALTY_BUFFER,), jnp.float32),
    )
    return fm.observe(f, theta0, theta0, target0), state


def reset(key: jax.Array, params: EnvParams):
    """``obs [3], state``: a new episode (initial pitch and target per the formulation)."""
    return reset_with_noise(jax.random.uniform(key, (NOISE_DIM,)), params)


def step_no_reset(noise: jax.Array, state: EnvState, action, params: EnvParams):
    """:func:`step_with_noise` without the automatic reset: ``obs`` and ``state`` are those the
    step reached even when the episode ends (for hosts that reset themselves: gymnasium)."""
    f = params.formulation
    voltage = fm.action_to_voltage(f, action)
    new_plant = plant.step(params.plant, state.plant, voltage)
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
        plant=new_plant, prev_theta=state.plant.theta, target=target, time=time,
        voltage_history=history,
    )
    info = {"voltage": voltage, "theta": theta, "deviation": deviation, "penalty": penalty}
    return next_obs, next_state, rew.astype(jnp.float32), terminated, truncated, info


def step_with_noise(noise: jax.Array, state: EnvState, action, params: EnvParams):
    """:func:`step` with its randomness given as pre-drawn uniforms ``noise [NOISE_DIM]``."""
    next_obs, next_state, rew, terminated, truncated, info = step_no_reset(noise, state, action, params)
    done = terminated | truncated
    reset_obs, reset_state = reset_with_noise(noise, params)
    obs = jnp.where(done, reset_obs, next_obs)
    state = jax.tree.map(lambda r, n: jnp.where(done, r, n), reset_state, next_state)
    return obs, state, rew, terminated, truncated, {"final_observation": next_obs, **info}


def step(key: jax.Array, state: EnvState, action, params: EnvParams):
    """``obs, state, reward, terminated, truncated, info`` after applying ``action`` for 0.1 s."""
    return step_with_noise(jax.random.uniform(key, (NOISE_DIM,)), state, action, params)
