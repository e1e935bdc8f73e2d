"""Tests of aero_jax.task.formulation: scaling, targets, action penalty and reward, by hand and numpy."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.task import formulation as fm
from aero_jax.task.formulation import Formulation

PROFILE_DEG = [0.0, 5.0, -5.0, 20.0, -20.0, 40.0, -40.0, 0.0]  # paper, Section III-C


def test_paper_constants():
    f = Formulation()
    assert list(fm.EVAL_PROFILE_DEG) == PROFILE_DEG
    np.testing.assert_allclose(np.asarray(f.profile), np.deg2rad(PROFILE_DEG), rtol=1e-6)
    assert f.max_voltage == 24.0
    assert f.pitch_scale == pytest.approx(math.pi / 2)
    assert f.velocity_scale == 0.2441
    assert f.target_redraw_prob == 0.01
    assert f.target_range == pytest.approx(math.radians(40))
    assert f.initial_pitch_range == pytest.approx(math.radians(40))
    assert f.penalty_window == 10
    assert f.pitch_limit == pytest.approx(math.pi / 2)
    assert f.profile_segment_steps == 100


@pytest.mark.parametrize("xp", [jnp, np])
def test_action_scaling(xp):
    norm = Formulation(normalize_action=True)
    raw = Formulation(normalize_action=False)
    a = np.array([-2.0, -1.0, -0.5, 0.0, 0.25, 1.0, 3.0], np.float32)
    # normalised Box [-1, 1] times 24 V, clipped first
    np.testing.assert_allclose(
        np.asarray(fm.action_to_voltage(norm, xp.asarray(a), xp)), [-24, -24, -12, 0, 6, 24, 24], rtol=1e-6
    )
    v = np.array([-30.0, -24.0, -10.0, 0.0, 5.0, 24.0, 100.0], np.float32)
    # raw Box of +-24 V, clipped
    np.testing.assert_allclose(
        np.asarray(fm.action_to_voltage(raw, xp.asarray(v), xp)), [-24, -24, -10, 0, 5, 24, 24], rtol=1e-6
    )
    assert float(fm.action_bound(norm, xp)) == 1.0
    assert float(fm.action_bound(raw, xp)) == 24.0


@pytest.mark.parametrize("xp", [jnp, np])
def test_observation_scaling(xp):
    theta, prev, target = 0.5, 0.4, -0.3
    obs = np.asarray(
        fm.observe(Formulation(normalize_observation=True), xp.asarray(theta), xp.asarray(prev), xp.asarray(target), xp)
    )
    # (0.5 / 1.5708, 0.1 / 0.2441, -0.3 / 1.5708) = (0.318310, 0.409668, -0.190986)
    np.testing.assert_allclose(obs, [0.318310, 0.409668, -0.190986], rtol=1e-5)
    obs = np.asarray(fm.observe(Formulation(), xp.asarray(theta), xp.asarray(prev), xp.asarray(target), xp))
    np.testing.assert_allclose(obs, [0.5, 0.1, -0.3], rtol=1e-6)


@pytest.mark.parametrize("repeat", [True, False])
def test_profile_target(repeat):
    f = Formulation(profile_repeat=repeat)
    t = np.arange(2400)
    got = np.asarray(fm.profile_target(f, jnp.asarray(t)))
    seg = t // 100
    idx = seg % 8 if repeat else np.minimum(seg, 7)
    np.testing.assert_allclose(got, np.deg2rad(np.array(PROFILE_DEG)[idx]), rtol=1e-6)
    # the first segment boundaries, by hand
    assert float(fm.profile_target(f, 99)) == 0.0
    assert float(fm.profile_target(f, 100)) == pytest.approx(math.radians(5), rel=1e-6)
    assert float(fm.profile_target(f, 650)) == pytest.approx(math.radians(-40), rel=1e-6)


def test_uniform_in_and_next_target():
    hw = math.radians(40)
    assert float(fm.uniform_in(hw, 0.0)) == pytest.approx(-hw)
    assert float(fm.uniform_in(hw, 0.5)) == pytest.approx(0.0)
    assert float(fm.uniform_in(hw, 0.75)) == pytest.approx(hw / 2)
    f = Formulation(random_targets=True)
    old = 0.1
    assert float(fm.next_target(f, old, 5, 0.005, 0.75)) == pytest.approx(hw / 2)  # 0.005 < 1 %
    assert float(fm.next_target(f, old, 5, 0.5, 0.75)) == pytest.approx(old)  # no redraw
    fixed = Formulation(random_targets=False)
    assert float(fm.next_target(fixed, old, 300, 0.0, 0.75)) == pytest.approx(math.radians(20), rel=1e-6)
    assert float(fm.initial_target(f, 0.25)) == pytest.approx(-hw / 2)
    assert float(fm.initial_target(fixed, 0.25)) == 0.0
    assert float(fm.initial_pitch(Formulation(random_initial_pitch=True), 1.0)) == pytest.approx(hw)
    assert float(fm.initial_pitch(Formulation(random_initial_pitch=False), 1.0)) == 0.0


def numpy_penalty(u, window, pad_zeros):
    """std (ddof=0) of u over the last `window` steps including the current one."""
    out = []
    for t in range(len(u)):
        w = list(u[max(0, t - window + 1) : t + 1])
        if pad_zeros:
            w = [0.0] * (window - len(w)) + w
        out.append(np.std(np.array(w, np.float64)))
    return np.array(out)


@pytest.mark.parametrize("xp", [jnp, np])
@pytest.mark.parametrize("window", [10, 3, fm.PENALTY_BUFFER])
@pytest.mark.parametrize("pad", [False, True])
def test_penalty_std_against_numpy(xp, window, pad):
    # 45 steps: longer than the 32-slot ring buffer, so the wrap-around is exercised
    u = np.random.default_rng(window).uniform(-1, 1, 45).astype(np.float32)
    f = Formulation(penalty_window=window, penalty_pad_zeros=pad)
    hist = xp.zeros((fm.PENALTY_BUFFER,), xp.float32)
    got = []
    for t, ut in enumerate(u):
        hist = fm.push_voltage(hist, t, xp.float32(ut), xp)
        got.append(float(fm.penalty_std(f, hist, t, xp)))
    expected = numpy_penalty(u, window, pad)
    np.testing.assert_allclose(got, expected, atol=2e-6)
    if not pad:
        assert got[0] == 0.0  # a single sample has no spread


def test_penalty_by_hand():
    # voltages 24, 0, -24 V -> u = 1, 0, -1; window of 10, no padding:
    # t=0: std{1} = 0;  t=1: std{1,0} = 0.5;  t=2: std{1,0,-1} = sqrt(2/3) = 0.816497
    # padded with 7 zeros at t=2: mean 0, var = 2/10, std = 0.447214
    f = Formulation()
    hist = jnp.zeros((fm.PENALTY_BUFFER,))
    got = []
    for t, u in enumerate([1.0, 0.0, -1.0]):
        hist = fm.push_voltage(hist, t, u)
        got.append(float(fm.penalty_std(f, hist, t)))
    np.testing.assert_allclose(got, [0.0, 0.5, 0.816497], atol=1e-6)
    assert float(fm.penalty_std(f.replace(penalty_pad_zeros=True), hist, 2)) == pytest.approx(0.447214, abs=1e-6)


@pytest.mark.parametrize("xp", [jnp, np])
def test_reward(xp):
    f = Formulation(action_penalty=0.25)
    # -|0.3 - 0.1| - 0.25 * 0.4 = -0.3
    assert float(fm.reward(f, 0.3, 0.1, 0.4, False, 10, xp)) == pytest.approx(-0.3, abs=1e-6)
    # termination: scaled by the remaining steps (10, cap inf) -> -3.0
    assert float(fm.reward(f, 0.3, 0.1, 0.4, True, 10, xp)) == pytest.approx(-3.0, abs=1e-5)
    capped = f.replace(termination_remaining_cap=4.0)
    assert float(fm.reward(capped, 0.3, 0.1, 0.4, True, 10, xp)) == pytest.approx(-1.2, abs=1e-5)
    assert float(fm.reward(capped, 0.3, 0.1, 0.4, True, 2, xp)) == pytest.approx(-0.6, abs=1e-5)
    assert float(fm.reward(capped, 0.3, 0.1, 0.4, False, 2, xp)) == pytest.approx(-0.3, abs=1e-6)
