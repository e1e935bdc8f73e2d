"""The paper's evaluation: an 80 s deterministic run on the fixed target profile.

Section III-B: "All performance metrics were recorded on an evaluation environment identical
to the environment from the baseline problem formulation" -- the fixed profile 0, 5, -5, 20,
-20, 40, -40, 0 degrees in 10 s segments, from 0 degrees, 800 steps -- with each run's own
observation and action scaling. Metrics: the mean |theta - r| [deg] (the paper's deviation),
the mean |V| [V], and per segment the rise time, overshoot and steady-state error of the
authors' earlier paper (arXiv 2408.15633).

A policy that drives the beam into the pitch limit must not score better than one that stays
in range. The evaluation does not reset: from the step at which |theta| >= pitch_limit on,
every remaining step is scored with the worst deviation possible in range, ``pitch_limit +
max |r|``, and the full ``max_voltage``. With the default 60 degree end stop the limit is never
reached; the rule matters for the no-end-stop sensitivity arms.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

from aero_jax.task import env as env_lib
from aero_jax.task.env import EnvParams

EVAL_STEPS = 800
"""80 s at 0.1 s."""
SETTLE_STEPS = 20
"""Window at the end of each segment for the steady-state error [steps] (2 s)."""
THRESHOLD_DEG = 4.0
"""The paper's success threshold on the mean deviation [deg]: "steps to 4 degrees" is the first
evaluation at or under it (the sweep report, the cross-check, the hardware summary, the LQI's
Bryson weight)."""


@struct.dataclass
class EvalTrace:
    """One evaluation run, per step ``t = 0..799`` (leading batch axes under ``vmap``)."""

    theta: jax.Array
    """Pitch after step t [rad], ``[800]``."""
    target: jax.Array
    """Target shown at step t [rad], ``[800]``."""
    voltage: jax.Array
    """Applied voltage at step t [V], ``[800]``."""
    crashed: jax.Array
    """Whether the pitch limit had been reached by step t, ``[800]`` bool."""


@struct.dataclass
class EvalMetrics:
    deviation_deg: jax.Array
    """Mean |theta - r| over the profile [deg] (worst-case after a crash)."""
    voltage: jax.Array
    """Mean |V| over the profile [V] (max_voltage after a crash)."""
    crashed: jax.Array
    """The pitch limit was reached [bool]."""


def eval_params(params: EnvParams) -> EnvParams:
    """The evaluation environment of a run: the Baseline's task, the run's own scaling, on the
    run's nominal plant (a randomised run is evaluated on the plant its ranges are around)."""
    f = dataclasses.replace(
        params.formulation,
        random_targets=False,
        random_initial_pitch=False,
        episode_steps=EVAL_STEPS,
        action_penalty=0.0,
    )
    return dataclasses.replace(params, formulation=f, randomization=None)


def rollout(policy: Callable[[jax.Array], jax.Array], params: EnvParams) -> EvalTrace:
    """Run ``policy(obs [3]) -> action []`` deterministically on the evaluation profile.

    ``policy`` is applied as is (pass the Gaussian mean for SB3's ``deterministic=True``); the
    environment clips it to the action Box. Pure: ``jit`` and ``vmap`` pass through.
    """
    trace, _ = rollout_stateful(lambda obs, memory: (policy(obs), memory), (), params)
    return trace


def rollout_stateful(controller, init_state, params: EnvParams):
    """:func:`rollout` for a policy with memory: ``controller(obs [3], state) -> (action [], state)``.

    The evaluation environment, the step function and the crash bookkeeping of every
    evaluation; returns ``(EvalTrace [800], controller states [800])`` (the state after each
    step's decision). :func:`rollout` is this with an empty state (no leaves: the same program).
    """
    ep = eval_params(params)
    noise = jnp.zeros((env_lib.NOISE_DIM,), jnp.float32)  # no randomness in this task
    obs, state = env_lib.reset_with_noise(noise, ep)

    def one_step(carry, _):
        obs, state, crashed, memory = carry
        target = state.target
        action, memory = controller(obs, memory)
        obs, state, _, terminated, _, info = env_lib.step_with_noise(noise, state, action, ep)
        crashed = crashed | terminated
        return (obs, state, crashed, memory), (EvalTrace(info["theta"], target, info["voltage"], crashed), memory)

    _, (trace, states) = jax.lax.scan(one_step, (obs, state, jnp.array(False), init_state), None, length=EVAL_STEPS)
    return trace, states


def metrics(trace: EvalTrace, params: EnvParams) -> EvalMetrics:
    """The paper's two metrics of one trace (worst case for the steps after a crash)."""
    f = params.formulation
    worst = f.pitch_limit + jnp.max(jnp.abs(f.profile))
    deviation = jnp.where(trace.crashed, worst, jnp.abs(trace.theta - trace.target))
    voltage = jnp.where(trace.crashed, f.max_voltage, jnp.abs(trace.voltage))
    return EvalMetrics(
        deviation_deg=jnp.rad2deg(jnp.mean(deviation, axis=-1)),
        voltage=jnp.mean(voltage, axis=-1),
        crashed=jnp.any(trace.crashed, axis=-1),
    )


def evaluate(policy, params: EnvParams) -> tuple[EvalMetrics, EvalTrace]:
    """Rollout and metrics in one call."""
    trace = rollout(policy, params)
    return metrics(trace, params), trace


@struct.dataclass
class SegmentMetrics:
    """Control metrics per profile segment, each ``[n_segments]`` (NaN where undefined)."""

    rise_time: jax.Array
    """10 % -> 90 % of the step [s]; NaN for a zero step or if 90 % is never reached."""
    overshoot: jax.Array
    """Peak beyond the new target in the step's direction [% of the step]; NaN for a zero step."""
    steady_state_error: jax.Array
    """Mean |theta - r| over the last ``SETTLE_STEPS`` of the segment [deg]."""


def segment_metrics(trace: EvalTrace, dt: float = 0.1, seg: int = 100) -> SegmentMetrics:
    """Rise time, overshoot and steady-state error of each ``seg``-step segment of one trace.

    ``dt`` is the sample time [s]. Works under ``vmap`` over traces.
    """
    n = EVAL_STEPS // seg
    theta = trace.theta.reshape(n, seg)
    target = trace.target.reshape(n, seg)[:, 0]
    previous = jnp.concatenate([jnp.zeros((1,)), target[:-1]])  # the profile starts at rest at 0
    size = target - previous
    zero = jnp.abs(size) < 1e-9
    progress = (theta - previous[:, None]) / jnp.where(zero, 1.0, size)[:, None]
    steps = jnp.arange(seg)

    def first(mask):  # first index where mask holds, seg if never
        return jnp.min(jnp.where(mask, steps, seg), axis=-1)

    t10, t90 = first(progress >= 0.1), first(progress >= 0.9)
    rise = jnp.where(zero | (t90 >= seg), jnp.nan, (t90 - t10) * dt)
    overshoot = jnp.where(zero, jnp.nan, 100.0 * jnp.maximum(jnp.max(progress, axis=-1) - 1.0, 0.0))
    sse = jnp.rad2deg(jnp.mean(jnp.abs(theta[:, -SETTLE_STEPS:] - target[:, None]), axis=-1))
    return SegmentMetrics(rise_time=rise, overshoot=overshoot, steady_state_error=sse)
