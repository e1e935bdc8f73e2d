"""Tests of aero_jax.task.evaluation: the 80 s profile run, its metrics and the per-segment metrics."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.task import env, evaluation
from aero_jax.task.evaluation import EvalTrace

PROFILE_DEG = np.array([0.0, 5.0, -5.0, 20.0, -20.0, 40.0, -40.0, 0.0])


@jax.jit
def evaluate_constant(action, params):
    return evaluation.evaluate(lambda obs: action, params)


def test_zero_policy_deviation_is_mean_abs_profile():
    # theta stays exactly 0, so the deviation is mean |r| = (0+5+5+20+20+40+40+0)/8 = 16.25 deg
    for preset in ("baseline", "new_setting"):  # evaluation ignores random targets/pitch/horizon
        m, trace = evaluate_constant(jnp.float32(0.0), env.make_params(preset))
        assert float(m.deviation_deg) == pytest.approx(16.25, abs=1e-4)
        assert float(m.voltage) == 0.0 and not bool(m.crashed)
        assert trace.theta.shape == (800,)
        np.testing.assert_allclose(np.asarray(trace.target), np.deg2rad(np.repeat(PROFILE_DEG, 100)), rtol=1e-6)


def test_metrics_of_a_running_policy_by_hand():
    # constant 6 V: mean |V| = 6; deviation recomputed from the trace in numpy
    p = env.make_params("baseline")
    m, tr = evaluate_constant(jnp.float32(6.0), p)
    assert float(m.voltage) == pytest.approx(6.0)
    theta = np.asarray(tr.theta, np.float64)
    target = np.deg2rad(np.repeat(PROFILE_DEG, 100))
    assert float(m.deviation_deg) == pytest.approx(np.degrees(np.mean(np.abs(theta - target))), rel=1e-5)
    # the beam settles at the static balance of 6 V: sin(theta) = 6 * 3.46407e-3 / 2.834109e-2
    assert theta[-1] == pytest.approx(math.asin(6 * 3.46407e-3 / 2.834109e-2), abs=1e-3)
    # normalised arm: action 0.25 is the same 6 V
    m2, _ = evaluate_constant(jnp.float32(0.25), env.make_params("new_setting"))
    assert float(m2.deviation_deg) == pytest.approx(float(m.deviation_deg), rel=1e-5)


def test_crash_rule():
    p = env.make_params("baseline", end_stop=math.inf)
    m, tr = evaluate_constant(jnp.float32(24.0), p)
    crashed = np.asarray(tr.crashed)
    assert bool(m.crashed) and crashed[-1]
    k = int(np.argmax(crashed))  # first step at which |theta| >= pi/2
    theta = np.asarray(tr.theta, np.float64)
    assert abs(theta[k]) >= math.pi / 2 and np.all(np.abs(theta[:k]) < math.pi / 2)
    assert np.all(crashed[k:])
    # from the crash on every step scores the worst in-range deviation: 90 + 40 = 130 deg
    target = np.deg2rad(np.repeat(PROFILE_DEG, 100))
    dev = np.concatenate([np.abs(theta[:k] - target[:k]), np.full(800 - k, math.radians(130.0))])
    assert float(m.deviation_deg) == pytest.approx(np.degrees(dev.mean()), rel=1e-5)
    # and the full 24 V
    assert float(m.voltage) == pytest.approx(
        (np.sum(np.abs(np.asarray(tr.voltage[:k]))) + 24.0 * (800 - k)) / 800, rel=1e-5
    )
    # No trajectory that stays inside +-90 deg can score worse: |theta - r| < 90 + 40 at every step.
    assert float(m.deviation_deg) > 100.0
    for action in (0.0, 24.0, -24.0):  # staying in range: on the 60 deg end stop or at rest
        m_in, _ = evaluate_constant(jnp.float32(action), env.make_params("baseline"))
        assert not bool(m_in.crashed)
        assert float(m.deviation_deg) >= float(m_in.deviation_deg)


def synthetic_trace(reach=None):
    """Per segment (previous target p, new target r, step s = r - p): progress f(j) of
    theta = p + s f(j): 0, 0.05, 0.15, 0.5, 0.85, 0.95, 1.2 (peak), then 1.0; the last 20 steps
    sit 0.1 deg above r. 10 % is crossed at j = 2, 90 % at j = 5: rise 3 steps = 0.3 s;
    overshoot 20 %; steady-state error 0.1 deg. Segment `reach` only ever gets to 50 %."""
    target = np.deg2rad(PROFILE_DEG)
    prev = np.concatenate([[0.0], target[:-1]])
    f = np.ones(100)
    f[:7] = [0.0, 0.05, 0.15, 0.5, 0.85, 0.95, 1.2]
    theta = []
    for i, (p, r) in enumerate(zip(prev, target)):
        fi = f.copy()
        if i == reach:
            fi = np.minimum(f, 0.5)
        th = p + (r - p) * fi
        if i != reach:
            th[80:] = r + math.radians(0.1)
        theta.append(th)
    theta = np.concatenate(theta)
    return EvalTrace(
        theta=jnp.asarray(theta, jnp.float32),
        target=jnp.asarray(np.repeat(target, 100), jnp.float32),
        voltage=jnp.zeros(800),
        crashed=jnp.zeros(800, bool),
    )


def test_segment_metrics_on_synthetic_trace():
    sm = evaluation.segment_metrics(synthetic_trace(reach=3))
    rise, over, sse = np.asarray(sm.rise_time), np.asarray(sm.overshoot), np.asarray(sm.steady_state_error)
    # segment 0 is a zero step (0 -> 0): rise time and overshoot undefined
    assert np.isnan(rise[0]) and np.isnan(over[0])
    # segment 3 (-5 -> 20 deg) reaches only 50 %: no rise time, no overshoot;
    # its steady-state error is |p + 0.5 s - r| = 0.5 * 25 = 12.5 deg
    assert np.isnan(rise[3]) and over[3] == pytest.approx(0.0, abs=1e-4)
    assert sse[3] == pytest.approx(12.5, abs=1e-3)
    others = [1, 2, 4, 5, 6, 7]
    np.testing.assert_allclose(rise[others], 0.3, atol=1e-6)
    np.testing.assert_allclose(over[others], 20.0, atol=1e-3)
    sse_ok = np.delete(sse, 3)
    np.testing.assert_allclose(sse_ok, 0.1, atol=1e-4)
    # dt scales the rise time
    sm2 = evaluation.segment_metrics(synthetic_trace(), dt=0.5)
    np.testing.assert_allclose(np.asarray(sm2.rise_time)[1:], 1.5, atol=1e-5)


def test_segment_metrics_vmap():
    traces = jax.tree.map(lambda *x: jnp.stack(x), synthetic_trace(), synthetic_trace(reach=5))
    sm = jax.vmap(evaluation.segment_metrics)(traces)
    assert sm.rise_time.shape == (2, 8)
    assert np.isnan(np.asarray(sm.rise_time)[1, 5]) and not np.isnan(np.asarray(sm.rise_time)[0, 5])


def test_eval_params_is_baseline_task_with_own_scaling():
    p = env.make_params("new_setting+action_penalty")
    f = evaluation.eval_params(p).formulation
    assert not f.random_targets and not f.random_initial_pitch
    assert f.episode_steps == 800 and f.action_penalty == 0.0
    assert f.normalize_action and f.normalize_observation
