"""Classical reference: an LQI controller designed on the plant model, on the paper's profile.

How far is RL from a control engineer's first answer? This module designs that answer by a
fixed textbook procedure, with no tuning against the evaluation, and scores it with the same
evaluation as the RL policies (:mod:`aero_jax.task.evaluation`: the 80 s profile, mean |theta - r|
in degrees, mean |V|, and the per-segment rise time, overshoot and steady-state error).

Design procedure (every number is stated here and in ``rows.json``):

1. **Linearise** :func:`aero_jax.task.plant.derivatives` at rest at theta = 0 (the profile's start
   and mean) with ``jax.jacfwd``: ``dx/dt = A x + B V``, ``x = (theta [rad], theta_dot [rad/s],
   rotor [rad/s])``. The model is the simulator's, not a second one.
2. **Discretise** with a zero-order hold at the sample time dt = 0.1 s:
   ``expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, 1]]`` (Van Loan), the matrix exponential by
   scaling and squaring of its Taylor series, in numpy.
3. **Augment** with the integral of the tracking error, ``z_{k+1} = z_k + dt (theta_k - r)``
   [rad s], the "I" of LQI: it removes the steady-state error the linear model leaves (the
   gravity torque is ``sin(theta)``, not ``theta``).
4. **Weights by Bryson's rule**, ``Q_ii = 1 / x_i,max^2``, ``R = 1 / V_max^2``:

   * pitch error: ``e_max = 4 deg``, the paper's success threshold for the mean deviation;
   * integral: ``z_max = e_max * 2 s``, an error of e_max held over the 2 s window in which the
     evaluation measures the steady-state error (``evaluation.SETTLE_STEPS``);
   * pitch rate and rotor speed: not performance outputs, weight 0;
   * voltage: ``V_max = 24 V``, the amplifier's range.

5. **Gain** ``K = (R + B'PB)^-1 B'PA`` from the discrete algebraic Riccati equation, solved by
   iterating the Riccati difference equation from ``P = Q`` to a fixed point (numpy).
6. **Reference input** as in Franklin, Powell & Emami-Naeini (*Feedback Control of Dynamic
   Systems*, "introduction of the reference input"): ``Nx, Nu`` with
   ``[[Ad - I, Bd], [C, 0]] [Nx; Nu] = [0; 1]`` give the model's equilibrium at theta = r, and
   ``V = Nu r - Kx (x - Nx r) - Kz z``. The integrator then only corrects model error.
7. **Anti-windup** by clamping (conditional integration): the integral is frozen in a step
   whose unsaturated voltage lies beyond +-24 V and whose integration would push it further.
   The 80-degree steps of the profile saturate any linear gain that meets step 4.

What the controller sees: the RL observation (theta, omega = theta_k - theta_{k-1}, r), un-scaled
per the formulation, plus its own memory (the voltage it applied and its rotor estimate). The
rotor speed is not measured: it is a first-order lag of the voltage that no other state
drives, so the controller simulates it forward from the applied voltage with the ZOH model
(``w_k = Ad[2,2] w_{k-1} + Bd[2] V_{k-1}``; exact on the model, any initial error decays with
the rotor's 0.15 s time constant). The pitch rate is reconstructed from the two pitch samples
with the same model (a minimal-order deadbeat observer): the first row of
``x_k = Ad x_{k-1} + Bd V_{k-1}`` gives ``theta_dot_{k-1}``, the second propagates it to
``theta_dot_k``. Unlike omega / dt, which is the mean rate over the last step, this is the rate
at sample k, which the LQR gain assumes.

``python -m aero_jax.classical`` prints :func:`reference_rows` and writes
``results/classical/trace.png`` and ``rows.json``.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from aero_jax.store.files import atomic_write_text
from aero_jax.task import env as env_lib
from aero_jax.task import evaluation, figures, plant
from aero_jax.task.env import EnvParams

# Bryson's-rule numbers of step 4 (module docstring).
E_MAX_DEG = evaluation.THRESHOLD_DEG
"""Largest acceptable pitch error [deg]: the paper's 4-degree success threshold."""
INTEGRAL_WINDOW_S = evaluation.SETTLE_STEPS * 0.1
"""z_max = e_max * this [s]: the evaluation's steady-state window (2 s)."""
V_MAX = 24.0
"""Largest acceptable voltage [V]: the amplifier's range."""


# --------------------------------------------------------------------------------------
# Linear algebra (numpy, float64)
# --------------------------------------------------------------------------------------


def expm(m: np.ndarray, terms: int = 24) -> np.ndarray:
    """Matrix exponential ``[n, n]`` by scaling and squaring of the Taylor series.

    The matrix is scaled by 2^-s until its 1-norm is <= 0.5, where 24 Taylor terms are exact
    to float64 rounding (the remainder is below 0.5^25 / 25!), then squared s times.
    """
    m = np.asarray(m, np.float64)
    norm = np.linalg.norm(m, 1)
    s = max(0, int(math.ceil(math.log2(norm / 0.5)))) if norm > 0 else 0
    x = m / 2.0**s
    result = np.eye(m.shape[0])
    term = np.eye(m.shape[0])
    for k in range(1, terms + 1):
        term = term @ x / k
        result = result + term
    for _ in range(s):
        result = result @ result
    return result


def c2d_zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of ``dx/dt = a x + b u``: ``(Ad [n, n], Bd [n, m])``.

    Van Loan: ``expm([[a, b], [0, 0]] dt) = [[Ad, Bd], [0, I]]``, so ``Ad = e^(a dt)`` and
    ``Bd = int_0^dt e^(a s) ds b``.
    """
    a, b = np.atleast_2d(a).astype(np.float64), np.asarray(b, np.float64).reshape(a.shape[0], -1)
    n, m = b.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a, b
    e = expm(block * dt)
    return e[:n, :n], e[:n, n:]


def solve_dare(a, b, q, r, tol: float = 1e-12, max_iter: int = 100_000) -> tuple[np.ndarray, int]:
    """Stabilising solution ``P [n, n]`` of the discrete algebraic Riccati equation
    ``P = A'PA - A'PB (R + B'PB)^-1 B'PA + Q`` and the iterations taken.

    The Riccati difference equation iterated from ``P = Q`` (the cost-to-go of a growing
    horizon) converges to it when (A, B) is stabilisable and (A, Q^1/2) detectable; stops when
    the largest change is below ``tol`` relative to the largest entry.
    """
    p = np.asarray(q, np.float64).copy()
    for i in range(1, max_iter + 1):
        bpa = b.T @ p @ a
        p_next = a.T @ p @ a - bpa.T @ np.linalg.solve(r + b.T @ p @ b, bpa) + q
        p_next = 0.5 * (p_next + p_next.T)  # keep it symmetric against rounding drift
        if np.max(np.abs(p_next - p)) <= tol * max(1.0, np.max(np.abs(p_next))):
            return p_next, i
        p = p_next
    raise RuntimeError(f"solve_dare: no convergence in {max_iter} iterations")


def dare_residual(a, b, q, r, p) -> float:
    """Largest entry of ``A'PA - A'PB (R + B'PB)^-1 B'PA + Q - P`` relative to ``max |P|``."""
    bpa = b.T @ p @ a
    res = a.T @ p @ a - bpa.T @ np.linalg.solve(r + b.T @ p @ b, bpa) + q - p
    return float(np.max(np.abs(res)) / np.max(np.abs(p)))


def _lqr_gain(a, b, q, r, p) -> np.ndarray:
    """Discrete LQR gain ``K [m, n] = (R + B'PB)^-1 B'PA`` (control ``u = -K x``)."""
    return np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)


def _bryson(max_values) -> np.ndarray:
    """Bryson's rule: ``diag(1 / x_max^2)``, 0 for an entry of ``inf`` (not weighted)."""
    x = np.asarray(max_values, np.float64)
    return np.diag(np.where(np.isinf(x), 0.0, 1.0 / np.where(np.isinf(x), 1.0, x) ** 2))


# --------------------------------------------------------------------------------------
# Design
# --------------------------------------------------------------------------------------


def _linearize(p: plant.Aero2Params, theta0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(A [3, 3], B [3, 1])`` of :func:`plant.derivatives` at rest at ``theta0`` [rad] under
    the voltage that holds it there, by ``jax.jacfwd`` (float32 derivatives, returned as float64)."""
    v0 = plant.steady_state_voltage(p, theta0)
    w0 = (p.kt / p.Rm) * v0 / (p.kt * p.km / p.Rm + p.kd)

    def f(x, v):
        d = plant.derivatives(p, plant.PlantState(theta=x[0], theta_dot=x[1], rotor=x[2]), v)
        return jnp.stack([d.theta, d.theta_dot, d.rotor])

    x0 = jnp.array([theta0, 0.0, w0], jnp.float32)
    a = jax.jacfwd(f, 0)(x0, jnp.float32(v0))
    b = jax.jacfwd(f, 1)(x0, jnp.float32(v0))
    return np.asarray(a, np.float64), np.asarray(b, np.float64).reshape(3, 1)


@dataclass(frozen=True)
class LQIDesign:
    """The numbers of the design procedure (module docstring), all numpy float64."""

    dt: float
    a: np.ndarray  # [3, 3] continuous-time A
    b: np.ndarray  # [3, 1]
    ad: np.ndarray  # [3, 3] ZOH
    bd: np.ndarray  # [3, 1]
    a_aug: np.ndarray  # [4, 4] with the integral state
    b_aug: np.ndarray  # [4, 1]
    q: np.ndarray  # [4, 4] Bryson
    r: np.ndarray  # [1, 1]
    p: np.ndarray  # [4, 4] DARE solution
    dare_iterations: int
    k: np.ndarray  # [1, 4] (V/rad, V s/rad, V s/rad, V/(rad s))
    nx: np.ndarray  # [3] equilibrium state per rad of reference
    nu: float  # equilibrium voltage per rad of reference [V/rad]
    max_voltage: float
    bryson_max: tuple  # (e_max [rad], theta_dot_max, rotor_max, z_max [rad s], V_max [V])

    @property
    def closed_loop_eigenvalues(self) -> np.ndarray:
        """Eigenvalues ``[4]`` of ``A_aug - B_aug K`` (the unsaturated loop on the model)."""
        return np.linalg.eigvals(self.a_aug - self.b_aug @ self.k)


def design_lqi(
    params: EnvParams, e_max_deg: float = E_MAX_DEG, integral_window_s: float = INTEGRAL_WINDOW_S, v_max: float = V_MAX
) -> LQIDesign:
    """Steps 1-6 of the module docstring for the plant and sample time of ``params``."""
    p = params.plant
    dt = float(p.dt)
    a, b = _linearize(p)
    ad, bd = c2d_zoh(a, b, dt)
    c = np.array([[1.0, 0.0, 0.0]])
    a_aug = np.block([[ad, np.zeros((3, 1))], [dt * c, np.ones((1, 1))]])
    b_aug = np.vstack([bd, np.zeros((1, 1))])
    e_max = math.radians(e_max_deg)
    bryson_max = (e_max, math.inf, math.inf, e_max * integral_window_s, v_max)
    q = _bryson(bryson_max[:4])
    r = _bryson(bryson_max[4:])
    pr, iterations = solve_dare(a_aug, b_aug, q, r)
    k = _lqr_gain(a_aug, b_aug, q, r, pr)
    n = np.linalg.solve(np.block([[ad - np.eye(3), bd], [c, np.zeros((1, 1))]]), np.array([0, 0, 0, 1.0]))
    return LQIDesign(
        dt=dt,
        a=a,
        b=b,
        ad=ad,
        bd=bd,
        a_aug=a_aug,
        b_aug=b_aug,
        q=q,
        r=r,
        p=pr,
        dare_iterations=iterations,
        k=k,
        nx=n[:3],
        nu=float(n[3]),
        max_voltage=float(params.formulation.max_voltage),
        bryson_max=bryson_max,
    )


# --------------------------------------------------------------------------------------
# The controller as a policy with memory
# --------------------------------------------------------------------------------------


@struct.dataclass
class ControllerState:
    """What the controller remembers between steps (scalars, float32)."""

    rotor: jax.Array
    """Rotor-speed estimate at the previous sample [rad/s]."""
    voltage: jax.Array
    """Voltage applied at the previous sample (after the clip) [V]."""
    integral: jax.Array
    """Integral of theta - r [rad s]."""
    first: jax.Array
    """No previous sample yet (bool): the reset state is at rest."""
    theta_dot: jax.Array
    """Pitch-rate estimate at the current sample [rad/s] (logged, not fed back)."""

    @classmethod
    def initial(cls) -> "ControllerState":
        z = jnp.zeros((), jnp.float32)
        return cls(rotor=z, voltage=z, integral=z, first=jnp.array(True), theta_dot=z)


def lqi_step(design: LQIDesign, params: EnvParams, obs: jax.Array, cs: ControllerState):
    """One control step: ``(action [], new ControllerState)`` for ``obs [3]`` of ``params``'
    formulation (scaled if it normalises; the action in its units)."""
    f = params.formulation
    angle = jnp.where(f.normalize_observation, f.pitch_scale, 1.0)
    rate = jnp.where(f.normalize_observation, f.velocity_scale, 1.0)
    theta, omega, target = obs[0] * angle, obs[1] * rate, obs[2] * angle
    theta_prev = theta - omega
    ad, bd = design.ad, design.bd[:, 0]
    # Deadbeat reconstruction from the model (module docstring).
    rate_prev = (theta - ad[0, 0] * theta_prev - ad[0, 2] * cs.rotor - bd[0] * cs.voltage) / ad[0, 1]
    theta_dot = ad[1, 0] * theta_prev + ad[1, 1] * rate_prev + ad[1, 2] * cs.rotor + bd[1] * cs.voltage
    rotor = ad[2, 2] * cs.rotor + bd[2] * cs.voltage
    theta_dot = jnp.where(cs.first, 0.0, theta_dot)
    rotor = jnp.where(cs.first, 0.0, rotor)

    x = jnp.stack([theta, theta_dot, rotor])
    kx, kz = design.k[0, :3], design.k[0, 3]
    v_lin = design.nu * target - jnp.dot(kx, x - design.nx * target) - kz * cs.integral
    v = jnp.clip(v_lin, -design.max_voltage, design.max_voltage)
    # Clamping anti-windup: freeze the integral when saturated and it would saturate further.
    error = theta - target
    pushes_out = jnp.sign(-kz * error) == jnp.sign(v_lin)
    frozen = (jnp.abs(v_lin) > design.max_voltage) & pushes_out
    integral = cs.integral + jnp.where(frozen, 0.0, design.dt * error)
    new = ControllerState(
        rotor=rotor.astype(jnp.float32),
        voltage=v.astype(jnp.float32),
        integral=integral.astype(jnp.float32),
        first=jnp.array(False),
        theta_dot=theta_dot.astype(jnp.float32),
    )
    action = v / jnp.where(f.normalize_action, f.max_voltage, 1.0)
    return action.astype(jnp.float32), new


def evaluate_lqi(params: EnvParams | None = None, design: LQIDesign | None = None):
    """``(EvalMetrics, SegmentMetrics, EvalTrace, ControllerState [800])`` of the LQI on the
    evaluation profile of ``params`` (default: the Baseline)."""
    params = env_lib.make_params("baseline") if params is None else params
    design = design_lqi(params) if design is None else design
    ep = evaluation.eval_params(params)

    @jax.jit
    def run():
        trace, states = evaluation.rollout_stateful(
            functools.partial(lqi_step, design, ep), ControllerState.initial(), ep
        )
        return evaluation.metrics(trace, ep), evaluation.segment_metrics(trace, dt=design.dt), trace, states

    return run()


def _row(arm: str, m, s) -> dict:
    return {
        "arm": arm,
        "deviation": float(m.deviation_deg),
        "voltage": float(m.voltage),
        "rise_time_mean": float(np.nanmean(np.asarray(s.rise_time))),
        "overshoot_mean": float(np.nanmean(np.asarray(s.overshoot))),
        "steady_state_error_mean": float(np.nanmean(np.asarray(s.steady_state_error))),
    }


@functools.cache
def _rows_cached() -> tuple:
    m, s, _, _ = evaluate_lqi()
    return (_row("LQI (model-based)", m, s),)


def reference_rows() -> list[dict]:
    """One row per classical controller on the Baseline's 80 s profile:
    ``{"arm", "deviation" [deg], "voltage" [V], "rise_time_mean" [s], "overshoot_mean" [%],
    "steady_state_error_mean" [deg]}`` (segment means ignore undefined segments, as NaN)."""
    return [dict(r) for r in _rows_cached()]


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/classical", help="output folder")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    params = env_lib.make_params("baseline")
    design = design_lqi(params)
    m, s, trace, _ = evaluate_lqi(params, design)
    row = _row("LQI (model-based)", m, s)
    print(json.dumps([row], indent=2))
    eig = design.closed_loop_eigenvalues
    doc = {
        "rows": [row],
        "evaluation": "aero_jax.task.evaluation: Baseline 80 s profile, metrics() and segment_metrics()",
        "crashed": bool(m.crashed),
        "per_segment": {
            "rise_time_s": np.asarray(s.rise_time).tolist(),
            "overshoot_pct": np.asarray(s.overshoot).tolist(),
            "steady_state_error_deg": np.asarray(s.steady_state_error).tolist(),
        },
        "design": {
            "procedure": "LQI: jacfwd linearisation at theta=0, ZOH at dt, Bryson weights, DARE by "
            "Riccati iteration, Nx/Nu reference input, clamping anti-windup",
            "dt_s": design.dt,
            "bryson_max": {
                "pitch_error_deg": math.degrees(design.bryson_max[0]),
                "pitch_rate": "not weighted",
                "rotor_speed": "not weighted",
                "integral_deg_s": math.degrees(design.bryson_max[3]),
                "voltage_V": design.bryson_max[4],
            },
            "A": design.a.tolist(),
            "B": design.b[:, 0].tolist(),
            "Ad": design.ad.tolist(),
            "Bd": design.bd[:, 0].tolist(),
            "K": {
                "pitch_V_per_rad": design.k[0, 0],
                "rate_V_s_per_rad": design.k[0, 1],
                "rotor_V_s_per_rad": design.k[0, 2],
                "integral_V_per_rad_s": design.k[0, 3],
            },
            "Nx": design.nx.tolist(),
            "Nu_V_per_rad": design.nu,
            "dare_iterations": design.dare_iterations,
            "dare_residual": dare_residual(design.a_aug, design.b_aug, design.q, design.r, design.p),
            "closed_loop_eigenvalue_moduli": np.sort(np.abs(eig)).tolist(),
        },
    }
    atomic_write_text(out / "rows.json", json.dumps(doc, indent=2) + "\n")
    figures.plot_trace(
        trace,
        out / "trace.png",
        f"LQI (model-based) on the 80 s profile: {row['deviation']:.2f} deg, {row['voltage']:.2f} V",
    )
    print(f"wrote {out / 'rows.json'} and {out / 'trace.png'}")


if __name__ == "__main__":
    main()
