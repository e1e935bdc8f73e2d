"""The classical reference: its numerics against hand-checkable cases, and its closed loop."""

import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.task import env as env_lib
from aero_jax.task import evaluation, plant
from aero_jax.tools import classical


@pytest.fixture(scope="module")
def design():
    return classical.design_lqi(env_lib.make_params("baseline"))


@pytest.fixture(scope="module")
def evaluated(design):
    return classical.evaluate_lqi(env_lib.make_params("baseline"), design)


def test_zoh_of_a_scalar_system():
    # dx/dt = -2 x + 3 u held for 0.1 s: x1 = e^-0.2 x0 + (3/2)(1 - e^-0.2) u.
    ad, bd = classical.c2d_zoh(np.array([[-2.0]]), np.array([[3.0]]), 0.1)
    assert ad[0, 0] == pytest.approx(math.exp(-0.2), rel=1e-14)
    assert bd[0, 0] == pytest.approx(1.5 * (1.0 - math.exp(-0.2)), rel=1e-14)


def test_zoh_of_a_double_integrator_and_expm_of_a_rotation():
    # x'' = u: Ad = [[1, dt], [0, 1]], Bd = [dt^2/2, dt] (exact: the series terminates).
    ad, bd = classical.c2d_zoh(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), 0.1)
    np.testing.assert_allclose(ad, [[1.0, 0.1], [0.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(bd[:, 0], [0.005, 0.1], atol=1e-15)
    # A large norm exercises the scaling and squaring: expm([[0, w], [-w, 0]]) is a rotation.
    w = 7.3
    c, s = math.cos(w), math.sin(w)
    np.testing.assert_allclose(classical.expm(np.array([[0.0, w], [-w, 0.0]])), [[c, s], [-s, c]], atol=1e-12)


def test_dare_against_the_scalar_closed_form():
    # Scalar DARE p = a^2 p - a^2 b^2 p^2 / (r + b^2 p) + q  <=>
    # b^2 p^2 + (r (1 - a^2) - q b^2) p - q r = 0, stabilising root the positive one.
    a, b, q, r = 1.2, 0.5, 2.0, 0.3
    lin = r * (1 - a * a) - q * b * b
    expected = (-lin + math.sqrt(lin * lin + 4 * b * b * q * r)) / (2 * b * b)
    p, _ = classical.solve_dare(np.array([[a]]), np.array([[b]]), np.array([[q]]), np.array([[r]]))
    assert p[0, 0] == pytest.approx(expected, rel=1e-10)


def test_linear_model_has_the_documented_dynamics(design):
    # docs/plant.md: natural frequency about 1.1 rad/s, damping about 0.16,
    # rotor time constant about 0.15 s.
    eig = np.linalg.eigvals(design.a)
    pair = eig[np.abs(eig.imag) > 0][0]
    wn = abs(pair)
    assert wn == pytest.approx(1.1, abs=0.05)
    assert -pair.real / wn == pytest.approx(0.16, abs=0.01)
    rotor = eig[np.abs(eig.imag) == 0][0].real
    assert -1.0 / rotor == pytest.approx(0.15, abs=0.01)


def test_bryson_weights_riccati_residual_and_stability(design):
    q = np.diag(design.q)
    assert q[0] == pytest.approx(1.0 / math.radians(4.0) ** 2)
    assert q[1] == q[2] == 0.0
    assert q[3] == pytest.approx(1.0 / (math.radians(4.0) * 2.0) ** 2)
    assert design.r[0, 0] == pytest.approx(1.0 / 24.0**2)
    assert classical.dare_residual(design.a_aug, design.b_aug, design.q, design.r, design.p) < 1e-10
    assert np.all(np.linalg.eigvalsh(design.p) > 0)
    assert np.max(np.abs(design.closed_loop_eigenvalues)) < 1.0
    # The reference input: theta settles at r with the model's holding voltage per radian.
    v_per_rad = float(plant.steady_state_voltage(design_plant(), 1e-3)) / 1e-3
    assert design.nu == pytest.approx(v_per_rad, rel=1e-3)


def design_plant():
    return env_lib.make_params("baseline").plant


def test_tracks_the_profile(evaluated):
    """Bound: the paper's 4-degree success threshold on the mean deviation (the LQI must meet
    what the RL runs are asked to), a crash-free run, and every segment settled to 0.5 deg
    (the integrator's job; 4 encoder counts of 0.125 deg)."""
    m, s, trace, _ = evaluated
    assert not bool(m.crashed)
    assert float(m.deviation_deg) < 4.0
    assert 0.0 < float(m.voltage) < 24.0
    assert np.all(np.asarray(s.steady_state_error) < 0.5)
    assert np.all(np.abs(np.asarray(trace.voltage)) <= 24.0)


def test_observer_reconstructs_rate_and_rotor(design):
    """The deadbeat estimates match the simulator's state at each sample (nonlinear plant,
    so not exactly: the gravity torque is sin(theta)). Samples next to the end stop are left
    out of the rate check: the linear model has no stop, and the -80 degree step of the
    profile overshoots into it for one step (at 61 s)."""
    ep = evaluation.eval_params(env_lib.make_params("baseline"))
    noise = jnp.zeros((env_lib.NOISE_DIM,))
    ctrl = functools.partial(classical.lqi_step, design, ep)

    def one(carry, _):
        obs, state, cs = carry
        truth = state.plant
        action, cs = ctrl(obs, cs)
        obs, state, *_ = env_lib.step_with_noise(noise, state, action, ep)
        return (obs, state, cs), (truth.theta, truth.theta_dot, truth.rotor, cs.theta_dot, cs.rotor)

    obs, state = env_lib.reset_with_noise(noise, ep)
    _, out = jax.jit(lambda: jax.lax.scan(one, (obs, state, classical.ControllerState.initial()), None, length=800))()
    theta, rate, rotor, rate_hat, rotor_hat = map(np.asarray, out)
    near_stop = np.abs(np.rad2deg(theta)) > 55.0
    near_stop[1:] |= near_stop[:-1]  # the estimate at k uses samples k and k-1
    assert near_stop.sum() < 10
    assert np.max(np.abs(rate_hat - rate)[~near_stop]) < 0.02  # rad/s; peaks are ~ 2 rad/s
    assert np.max(np.abs(np.asarray(rotor_hat - rotor))) < 0.05  # rad/s; peaks are ~ 400 rad/s


def test_reference_rows_and_cli(tmp_path, evaluated):
    rows = classical.reference_rows()
    assert [r["arm"] for r in rows] == ["LQI (model-based)"]
    assert set(rows[0]) == {
        "arm",
        "deviation",
        "voltage",
        "rise_time_mean",
        "overshoot_mean",
        "steady_state_error_mean",
    }
    assert rows[0]["deviation"] == pytest.approx(float(evaluated[0].deviation_deg), rel=1e-6)
    classical.main(["--out", str(tmp_path)])
    doc = json.loads((tmp_path / "rows.json").read_text())
    assert doc["rows"][0]["deviation"] == pytest.approx(rows[0]["deviation"], rel=1e-6)
    assert (tmp_path / "trace.png").stat().st_size > 10_000
