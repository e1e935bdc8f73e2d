"""The paper's problem formulations (Section III-IV, Table 1) as data.

A :class:`Formulation` holds every knob of Table 1, and every ambiguity this project had to
resolve, as a traced pytree leaf: ``normalize_action`` is a boolean array, not a Python
branch, so formulations of different arms stack along a leading axis and run through one
compiled, vmapped step. The functions below are the only definitions of the observation
scaling, the action scaling, the target signal, the action penalty and the termination
reward; the JAX environment, the evaluation, the gymnasium wrapper and the hardware loop all
call them (with ``jax.numpy`` or, on the host, ``numpy`` arrays).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from aero_jax.config import knob

_STEPS = dict(lo=1, hi=2**31 - 1, integer=True)  # a count of steps that fits int32

PENALTY_BUFFER = 32
"""Length of the ring buffer of past normalised voltages; ``penalty_window`` may not exceed it."""

EVAL_PROFILE_DEG = (0.0, 5.0, -5.0, 20.0, -20.0, 40.0, -40.0, 0.0)
"""The paper's fixed target profile [deg], one value per 10 s segment (Section III-C)."""


@struct.dataclass
class Formulation:
    """One problem formulation. Angles in rad, durations in steps of the plant's sample time."""

    # --- the knobs of Table 1 -------------------------------------------------------------
    normalize_observation: bool = knob(False)
    """Observation (theta, omega, r) divided by (pitch_scale, velocity_scale, pitch_scale)."""
    normalize_action: bool = knob(False)
    """Action Box [-1, 1] multiplied by ``max_voltage``; else a Box of +-``max_voltage`` volts."""
    episode_steps: int = knob(800, **_STEPS)
    """Truncation horizon [steps]: 800 = 80 s (Baseline) or 1,000,000 = 100,000 s (New)."""
    random_targets: bool = knob(False)
    """Each step, with probability ``target_redraw_prob``, a new target uniform in
    +-``target_range``; else the fixed profile ``EVAL_PROFILE_DEG``."""
    random_initial_pitch: bool = knob(False)
    """Initial pitch uniform in +-``initial_pitch_range`` at reset; else 0."""
    action_penalty: float = knob(0.0, 0.0, hi_closed=False)
    """Coefficient of the std of the normalised voltage over the last ``penalty_window`` steps,
    subtracted from the reward (Section IV-C, "Action Penalty")."""

    # --- constants the paper states -------------------------------------------------------
    max_voltage: float = knob(24.0, 0.0, 24.0, lo_closed=False)
    """Amplifier range [V]: actions are clipped to +-max_voltage (Section III)."""
    pitch_scale: float = knob(math.pi / 2, 0.0, lo_closed=False, hi_closed=False)
    """Divisor of pitch and target under observation normalisation [rad]."""
    velocity_scale: float = knob(0.2441, 0.0, lo_closed=False, hi_closed=False)
    """Divisor of the per-step velocity under observation normalisation [rad/step]. The paper
    gives 0.2441 without a unit; with omega = theta_t - theta_{t-1} it is read as rad per
    step (about 2.4 rad/s), which is what the plant reaches at full voltage."""
    target_redraw_prob: float = knob(0.01, 0.0, 1.0)
    """Probability per step of a new random target [-]."""
    target_range: float = knob(math.radians(40.0), 0.0, math.pi / 2, hi_closed=False)
    """Half-width of the random target distribution [rad]."""
    initial_pitch_range: float = knob(math.radians(40.0), 0.0, math.pi / 2, hi_closed=False)
    """Half-width of the random initial pitch distribution [rad]."""
    penalty_window: int = knob(10, 1, PENALTY_BUFFER, integer=True)
    """Window of the action penalty [steps]: 1 s = 10 steps."""
    pitch_limit: float = knob(math.pi / 2, 0.0, math.inf, lo_closed=False)
    """Termination angle [rad]: an episode ends when |theta| >= pitch_limit."""
    profile_segment_steps: int = knob(100, **_STEPS)
    """Length of one segment of the fixed profile [steps] (10 s)."""

    # --- ambiguities resolved here, each a parameter (README, "Modelling choices") ---------
    penalty_pad_zeros: bool = knob(False)
    """At the start of an episode fewer than ``penalty_window`` voltages exist. False (default):
    the std is taken over the steps so far (0 at the first step). True: the missing steps count
    as 0 V."""
    termination_remaining_cap: float = knob(math.inf, 1.0, math.inf)
    """The reward of the terminating step is multiplied by min(remaining steps, this cap).
    inf (default) is the paper read literally; 1 removes the scaling. With the default end stop
    (60 deg < pitch_limit) the termination never fires in simulation."""
    profile_repeat: bool = knob(True)
    """What the fixed target does after the 80 s profile in a longer episode: True (default)
    repeats it; False holds its last value (0 deg)."""
    profile: jax.Array = struct.field(default_factory=lambda: jnp.deg2rad(jnp.asarray(EVAL_PROFILE_DEG, jnp.float32)))
    """The fixed target profile [rad], one value per segment."""


# --------------------------------------------------------------------------------------
# Action and observation scaling
# --------------------------------------------------------------------------------------


def action_bound(f: Formulation, xp=jnp):
    """Half-width of the action Box in the formulation's action units (1 or volts)."""
    return xp.where(f.normalize_action, 1.0, f.max_voltage)


def action_to_voltage(f: Formulation, action, xp=jnp):
    """Clip an action to its Box and convert it to the applied voltage [V]."""
    bound = action_bound(f, xp)
    clipped = xp.clip(action, -bound, bound)
    return clipped * xp.where(f.normalize_action, f.max_voltage, 1.0)


def observe(f: Formulation, theta, prev_theta, target, xp=jnp):
    """The observation (theta, theta - theta_prev, r), shape ``(..., 3)``; scaled when normalised.

    Raw units: rad, rad per step, rad.
    """
    omega = theta - prev_theta
    scale_angle = xp.where(f.normalize_observation, f.pitch_scale, 1.0)
    scale_omega = xp.where(f.normalize_observation, f.velocity_scale, 1.0)
    return xp.stack([theta / scale_angle, omega / scale_omega, target / scale_angle], axis=-1)


# --------------------------------------------------------------------------------------
# Targets
# --------------------------------------------------------------------------------------


def profile_target(f: Formulation, t, xp=jnp):
    """The fixed profile's target [rad] at step ``t`` (int) of an episode."""
    n = f.profile.shape[-1]
    segment = t // f.profile_segment_steps
    index = xp.where(f.profile_repeat, segment % n, xp.minimum(segment, n - 1))
    return f.profile[index]


def uniform_in(half_width, u):
    """Map a uniform draw ``u`` in [0, 1) to the interval [-half_width, half_width)."""
    return (2.0 * u - 1.0) * half_width


def next_target(f: Formulation, target, t_next, u_redraw, u_value, xp=jnp):
    """The target after a step: a redraw with probability ``target_redraw_prob`` when random,
    else the fixed profile at ``t_next``."""
    redrawn = xp.where(u_redraw < f.target_redraw_prob, uniform_in(f.target_range, u_value), target)
    return xp.where(f.random_targets, redrawn, profile_target(f, t_next, xp))


def initial_target(f: Formulation, u_value, xp=jnp):
    """The target at reset: uniform in +-target_range when random, else the profile's first."""
    return xp.where(f.random_targets, uniform_in(f.target_range, u_value), profile_target(f, 0, xp))


def initial_pitch(f: Formulation, u_value, xp=jnp):
    """The pitch at reset [rad]: uniform in +-initial_pitch_range when random, else 0."""
    return xp.where(f.random_initial_pitch, uniform_in(f.initial_pitch_range, u_value), 0.0)


# --------------------------------------------------------------------------------------
# Reward
# --------------------------------------------------------------------------------------


def push_voltage(history, t, normalized_voltage, xp=jnp):
    """Write the normalised voltage of step ``t`` into the ring buffer ``history [PENALTY_BUFFER]``."""
    slot = t % PENALTY_BUFFER
    if xp is jnp:
        return history.at[slot].set(normalized_voltage)
    history = history.copy()
    history[slot] = normalized_voltage
    return history


def penalty_std(f: Formulation, history, t, xp=jnp):
    """Std (ddof=0) of the normalised voltage over the last ``penalty_window`` steps, the
    current step ``t`` (0-based, already written) included."""
    age = (t - xp.arange(PENALTY_BUFFER)) % PENALTY_BUFFER  # 0 = current step
    n_seen = xp.where(f.penalty_pad_zeros, f.penalty_window, xp.minimum(t + 1, f.penalty_window))
    # Slots not yet written this episode hold 0 (the buffer is cleared at reset), which is the
    # zero padding when penalty_pad_zeros is set.
    mask = age < n_seen
    n = xp.maximum(xp.sum(mask), 1)
    mean = xp.sum(xp.where(mask, history, 0.0)) / n
    var = xp.sum(xp.where(mask, (history - mean) ** 2, 0.0)) / n
    return xp.sqrt(var)


def reward(f: Formulation, theta, target, penalty, terminated, steps_left, xp=jnp):
    """-|theta - r| - action_penalty * penalty, scaled at termination.

    ``steps_left`` counts the steps of the episode from this one to the horizon (>= 1). At a
    termination the reward is multiplied by min(steps_left, termination_remaining_cap): the
    paper's "the reward is scaled by the remaining time steps".
    """
    base = -xp.abs(theta - target) - f.action_penalty * penalty
    scale = xp.minimum(xp.asarray(steps_left, dtype=base.dtype), f.termination_remaining_cap)
    return xp.where(terminated, base * scale, base)
