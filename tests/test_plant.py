"""Tests of aero_jax.task.plant against independent float64 numpy references.

The reference constants below are typed in from docs/plant.md (Quanser's
aero2_parameters.m table), not read from the package, and the reference right-hand side is
written from that note's model structure:

    Jeq w'  = (kt/Rm)(V - km w) - kd w
    Jp th'' = Dt (F0 - F1) - Dp th' - Mb g Dm sin(th),   F_i = kt_p w_i,  w_1 = -w_0
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.task import plant
from aero_jax.task.plant import Aero2Params, PlantState

# --- reference constants (docs/plant.md) -----------------------------------------------
REF = dict(
    Jp=0.0231,
    Dp=0.008,
    Mb=1.07,
    Dm=2.7e-3,
    Dt=0.16743,
    kt_p=0.0006,
    g=9.81,
    Rm=8.4,
    kt=0.042,
    km=0.042,
    kd=8e-5,
    Jr=4e-6,
    Jprop=4e-5,
)
JHUB = 0.5 * 0.003 * 0.0045**2  # 3 g disc, radius 4.5 mm: m r^2 / 2 = 3.0375e-8 kg m^2
JEQ = REF["Jr"] + REF["Jprop"] + JHUB  # 4.4030375e-5 kg m^2
END_STOP = math.radians(60.0)

# Hand-worked static gains (numbers written out so that a wrong constant anywhere shows):
#   rotor gain = (kt/Rm) / (kt km / Rm + kd) = 0.005 / (0.00021 + 0.00008) = 17.2414 rad/s/V
#   torque per volt = Dt * kt_p * 2 * gain = 0.16743 * 0.0012 * 17.2414 = 3.46407e-3 N m/V
#   gravity torque   = Mb g Dm = 1.07 * 9.81 * 0.0027 = 2.834109e-2 N m
ROTOR_GAIN = 0.005 / 0.00029
TORQUE_PER_VOLT = 0.16743 * 0.0006 * 2 * ROTOR_GAIN
GRAVITY_TORQUE = 1.07 * 9.81 * 0.0027


def ref_rhs(x, V, rho=1.0):
    """Float64 right-hand side of the reference model; x = (theta, theta_dot, w)."""
    th, om, w = x
    r = REF
    w_dot = ((r["kt"] / r["Rm"]) * (V - r["km"] * w) - r["kd"] * w) / JEQ

    def thrust(speed):  # forward kt_p * speed; reverse thrust reduced by rho
        return r["kt_p"] * speed if speed >= 0 else r["kt_p"] * rho * speed

    diff = thrust(w) - thrust(-w)  # rotor 1 turns at -w
    torque = r["Dt"] * diff - r["Dp"] * om - r["Mb"] * r["g"] * r["Dm"] * np.sin(th)
    return np.array([om, torque / r["Jp"], w_dot])


def ref_rk4(x, V, T, n, rho=1.0):
    """Float64 classical RK4 over T seconds in n sub-steps (no end stop)."""
    x = np.asarray(x, np.float64)
    h = T / n
    for _ in range(n):
        k1 = ref_rhs(x, V, rho)
        k2 = ref_rhs(x + 0.5 * h * k1, V, rho)
        k3 = ref_rhs(x + 0.5 * h * k2, V, rho)
        k4 = ref_rhs(x + h * k3, V, rho)
        x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def linear_AB():
    """Linearisation at theta = 0 of the reference model: x' = A x + B V."""
    r = REF
    A = np.array(
        [
            [0.0, 1.0, 0.0],
            [-GRAVITY_TORQUE / r["Jp"], -r["Dp"] / r["Jp"], r["Dt"] * 2 * r["kt_p"] / r["Jp"]],
            [0.0, 0.0, -(r["kt"] * r["km"] / r["Rm"] + r["kd"]) / JEQ],
        ]
    )
    B = np.array([0.0, 0.0, (r["kt"] / r["Rm"]) / JEQ])
    return A, B


def linear_step_response(V, times):
    """Analytic solution of the linear model from rest under constant V:
    x(t) = x_ss + expm(A t)(0 - x_ss), expm by eigen-decomposition (A has distinct eigenvalues)."""
    A, B = linear_AB()
    x_ss = -np.linalg.solve(A, B * V)
    lam, vec = np.linalg.eig(A)
    vinv = np.linalg.inv(vec)
    out = []
    for t in times:
        expm = (vec @ np.diag(np.exp(lam * t)) @ vinv).real
        out.append(x_ss + expm @ (-x_ss))
    return np.array(out)


@jax.jit
def simulate(p, x0, voltages):
    """States after each of len(voltages) plant steps."""

    def body(x, v):
        x = plant.step(p, x, v)
        return x, x

    return jax.lax.scan(body, x0, voltages)[1]


def state(theta, theta_dot, rotor):
    f = jnp.float32
    return PlantState(theta=f(theta), theta_dot=f(theta_dot), rotor=f(rotor))


# --------------------------------------------------------------------------------------


def test_default_constants_match_reference():
    p = Aero2Params()
    for name, value in REF.items():
        assert getattr(p, name) == pytest.approx(value, rel=1e-12), name
    assert p.Jhub == pytest.approx(JHUB, rel=1e-12)
    assert p.Jeq == pytest.approx(JEQ, rel=1e-12)
    assert p.reverse_thrust_ratio == 1.0
    assert p.end_stop == pytest.approx(END_STOP)
    assert p.restitution == 0.0
    assert p.dt == 0.1


def test_hand_gains():
    # The numbers the issue quotes, from the hand arithmetic above.
    assert ROTOR_GAIN == pytest.approx(17.24, abs=0.005)
    assert TORQUE_PER_VOLT == pytest.approx(3.46407e-3, rel=1e-5)
    # The reference note: natural frequency about 1.1 rad/s, damping ratio about 0.16.
    wn = math.sqrt(GRAVITY_TORQUE / REF["Jp"])  # sqrt(0.02834/0.0231) = 1.1077
    zeta = REF["Dp"] / (2 * math.sqrt(REF["Jp"] * GRAVITY_TORQUE))  # 0.008/0.05117 = 0.156
    assert wn == pytest.approx(1.1077, abs=1e-3)
    assert zeta == pytest.approx(0.1563, abs=1e-3)
    A, _ = linear_AB()
    lam = np.linalg.eigvals(A)
    osc = lam[np.abs(lam.imag) > 0]
    assert np.allclose(np.abs(osc), wn, rtol=1e-9)
    assert np.allclose(-osc.real / np.abs(osc), zeta, rtol=1e-9)


def test_zero_input_at_rest_stays_at_rest():
    tr = simulate(Aero2Params(), PlantState.at_rest(0.0), jnp.zeros((200,)))
    for leaf in (tr.theta, tr.theta_dot, tr.rotor):
        assert np.all(np.asarray(leaf) == 0.0)


def test_steady_pitch_solves_static_torque_balance():
    V = 2.0
    # sin(theta) = V * tpv / (Mb g Dm) = 2 * 3.46407e-3 / 2.834109e-2 = 0.244456
    theta_ss = math.asin(V * TORQUE_PER_VOLT / GRAVITY_TORQUE)  # 0.246958 rad = 14.15 deg
    assert math.degrees(theta_ss) == pytest.approx(14.15, abs=0.01)
    # Decay rate zeta*wn = Dp/(2 Jp) = 0.173/s: after 150 s the transient is e^-26 of its size.
    tr = simulate(Aero2Params(), PlantState.at_rest(0.0), jnp.full((1500,), V))
    assert float(tr.theta[-1]) == pytest.approx(theta_ss, abs=2e-6)
    assert abs(float(tr.theta_dot[-1])) < 1e-5
    assert float(tr.rotor[-1]) == pytest.approx(ROTOR_GAIN * V, rel=1e-5)  # 34.483 rad/s
    # the package's own inverse agrees with the hand balance
    assert float(plant.steady_state_voltage(Aero2Params(), theta_ss)) == pytest.approx(V, rel=1e-5)


def test_small_angle_step_response_matches_linear_solution():
    # V = 0.05 V: theta_ss = 0.05 * 3.464e-3 / 2.834e-2 = 6.11e-3 rad, peak about 1.6x that.
    # Error budget relative to max|theta|: sin(th) - th <= th^3/6 gives th^2/6 ~ 2e-5;
    # RK4 at h = 0.01 s on the fastest pole (6.6/s) has local error (h lam)^5/120 ~ 1e-8;
    # float32 rounding over 3000 sub-steps stays below ~1e-4. A 1 % error in any gain would
    # show as ~1e-2. Tolerance: 1e-3 of the peak.
    V, n = 0.05, 300
    times = 0.1 * np.arange(1, n + 1)
    lin = linear_step_response(V, times)
    tr = simulate(Aero2Params(), PlantState.at_rest(0.0), jnp.full((n,), V))
    theta = np.asarray(tr.theta, np.float64)
    peak = np.max(np.abs(lin[:, 0]))
    assert peak == pytest.approx(1.6 * V * TORQUE_PER_VOLT / GRAVITY_TORQUE, rel=0.1)
    assert np.max(np.abs(theta - lin[:, 0])) < 1e-3 * peak
    assert np.max(np.abs(np.asarray(tr.theta_dot) - lin[:, 1])) < 1e-3 * np.max(np.abs(lin[:, 1]))
    assert np.max(np.abs(np.asarray(tr.rotor) - lin[:, 2])) < 1e-3 * np.max(np.abs(lin[:, 2]))


def test_voltage_sign_mirrors_pitch():
    rng = np.random.default_rng(0)
    volts = rng.uniform(-24, 24, size=150).astype(np.float32)  # hits the end stops as well
    p = Aero2Params()
    up = simulate(p, PlantState.at_rest(0.0), jnp.asarray(volts))
    down = simulate(p, PlantState.at_rest(0.0), jnp.asarray(-volts))
    assert np.max(np.abs(up.theta)) > 0.3
    np.testing.assert_allclose(np.asarray(down.theta), -np.asarray(up.theta), atol=1e-6)
    np.testing.assert_allclose(np.asarray(down.rotor), -np.asarray(up.rotor), atol=1e-4)


def test_rk4_matches_fine_float64_reference_and_converges_at_fourth_order():
    x0, V = (0.3, 0.5, 20.0), 10.0
    ref = ref_rk4(x0, V, 0.1, 1000)

    def err(n):
        p = Aero2Params(substeps=n, end_stop=math.inf)
        x = plant.step(p, state(*x0), jnp.float32(V))
        return np.abs(np.array([x.theta, x.theta_dot, x.rotor], np.float64) - ref)

    e1, e2, e4, e10 = err(1), err(2), err(4), err(10)
    # Rotor speed and pitch rate carry the truncation error well above float32 rounding.
    for i in (1, 2):
        for coarse, fine in ((e1, e2), (e2, e4)):
            ratio = coarse[i] / fine[i]
            assert 12.0 < ratio < 28.0, (i, ratio)  # ~2^4; Euler would give 2, RK2 4
    # the default 10 sub-steps: close to the exact flow
    assert e10[0] < 1e-6 and e10[1] < 1e-6 and e10[2] < 1e-4 * abs(ref[2])


def test_reverse_thrust_ratio_matches_reference():
    x0 = (0.1, -0.2, -30.0)  # rotor turning backwards: reduced thrust
    for V in (-8.0, 8.0):
        ref = ref_rk4(x0, V, 0.1, 1000, rho=0.5)
        p = Aero2Params(reverse_thrust_ratio=0.5, end_stop=math.inf)
        x = plant.step(p, state(*x0), jnp.float32(V))
        got = np.array([x.theta, x.theta_dot, x.rotor], np.float64)
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)


def test_end_stop_holds_beam_inelastically():
    p = Aero2Params()
    stop = np.float32(END_STOP)
    for sign in (1.0, -1.0):
        tr = simulate(p, PlantState.at_rest(0.0), jnp.full((80,), 24.0 * sign))
        theta = np.asarray(tr.theta)
        assert np.all(np.abs(theta) <= stop)
        at_stop = np.abs(theta) == stop
        assert at_stop[-20:].all()  # reached and resting on it
        assert np.all(np.asarray(tr.theta_dot)[at_stop] == 0.0)


def test_apply_end_stop_by_hand():
    p = Aero2Params()
    x = plant.apply_end_stop(p, state(1.2, 3.0, 0.0))  # beyond, moving out: stop, v = 0
    assert float(x.theta) == pytest.approx(END_STOP, abs=1e-7) and float(x.theta_dot) == 0.0
    x = plant.apply_end_stop(p, state(-1.2, -3.0, 0.0))
    assert float(x.theta) == pytest.approx(-END_STOP, abs=1e-7) and float(x.theta_dot) == 0.0
    x = plant.apply_end_stop(p, state(1.2, -3.0, 0.0))  # beyond but moving in: velocity kept
    assert float(x.theta_dot) == -3.0
    x = plant.apply_end_stop(p, state(0.5, 3.0, 0.0))  # inside: untouched
    assert float(x.theta) == 0.5 and float(x.theta_dot) == 3.0
    x = plant.apply_end_stop(p.replace(restitution=0.5), state(1.2, 3.0, 0.0))
    assert float(x.theta_dot) == pytest.approx(-1.5)


def test_infinite_end_stop_removes_the_stop():
    tr = simulate(Aero2Params(end_stop=math.inf), PlantState.at_rest(0.0), jnp.full((60,), 24.0))
    # 24 V: V tpv / (Mb g Dm) = 2.93 > 1, no equilibrium: the beam swings over the top.
    assert np.max(np.asarray(tr.theta)) > math.pi / 2
    # and it follows the unconstrained float64 reference for the first steps
    x = np.zeros(3)
    for k in range(10):
        x = ref_rk4(x, 24.0, 0.1, 100)
        assert float(tr.theta[k]) == pytest.approx(x[0], rel=1e-4, abs=1e-6)


def test_grad_through_step_matches_linear_sensitivity():
    # At rest with V = 0 the sensitivity of one sample is the exact discretisation of the
    # linear model: x_1 = Ad x_0 + Bd V, Ad = expm(A dt), Bd = A^-1 (Ad - I) B; two samples
    # under the same V: d x_2 / d V = Bd + Ad Bd.
    A, B = linear_AB()
    lam, vec = np.linalg.eig(A)
    Ad = (vec @ np.diag(np.exp(lam * 0.1)) @ np.linalg.inv(vec)).real
    Bd = np.linalg.solve(A, (Ad - np.eye(3)) @ B)
    p = Aero2Params()

    def theta_after_two(v):
        x = plant.step(p, PlantState.at_rest(0.0), v)
        return plant.step(p, x, v).theta

    # (Differentiating w.r.t. the state as well multiplies XLA's compile time; V is enough.)
    g_v = float(jax.jit(jax.grad(theta_after_two))(jnp.float32(0.0)))
    assert np.isfinite(g_v) and g_v != 0.0
    # d theta_2 / d V = (Bd + Ad Bd)[0] = 9.56e-4 rad/V
    assert g_v == pytest.approx((Bd + Ad @ Bd)[0], rel=1e-4)


def test_vmap_over_params_and_states():
    ps = jax.tree.map(lambda *x: jnp.stack(x), Aero2Params(), Aero2Params(Dp=0.02), Aero2Params(Mb=2.0))
    xs = jax.tree.map(lambda *x: jnp.stack(x), state(0.1, 0.0, 0.0), state(0.0, 1.0, 5.0), state(-0.3, 0.0, 0.0))
    vs = jnp.array([1.0, -2.0, 3.0])
    out = jax.vmap(plant.step)(ps, xs, vs)
    for i, (p, x0) in enumerate(
        [
            (Aero2Params(), (0.1, 0.0, 0.0)),
            (Aero2Params(Dp=0.02), (0.0, 1.0, 5.0)),
            (Aero2Params(Mb=2.0), (-0.3, 0.0, 0.0)),
        ]
    ):
        one = plant.step(p, state(*x0), vs[i])
        np.testing.assert_allclose(float(out.theta[i]), float(one.theta), rtol=1e-6, atol=1e-7)
