"""Fitting Aero2Params fields to logs: multiple shooting, optax, Gauss-Newton curvature.

The loss is ``0.5 * sum(r^2)`` over the training windows, ``r`` in encoder counts
(:func:`aero_jax.identify.model.window_residuals`). Two stages:

1. ``optax.adam`` on the global vector ``z`` and the per-window initial states ``l`` together
   (robust far from the optimum, e.g. from the nominal plant to a unit 30 % off);
2. Levenberg-Marquardt (damped Gauss-Newton) steps on the same loss, with the Jacobian from
   ``jax.jacfwd`` per window and the per-window parameters eliminated by their Schur
   complement (block-sparse: a window's ``l`` touches its own residuals only). It converges
   to the precision the data allow and its matrix is the curvature used below.

Uncertainty: ``cov(z) = s^2 S^-1`` with ``S`` the Gauss-Newton matrix of ``z`` after the
per-window states are eliminated and ``s^2`` the residual variance per degree of freedom.
In log space ``std(z)`` is the relative standard deviation. A field whose ``std(z)`` exceeds
``rel_std_limit`` (or is not finite) is not identifiable from these logs: the least
determined one is fixed at its nominal value and the rest refitted, until every fitted field
is determined. The eigenvectors of ``S`` with the smallest eigenvalues are reported as the
directions the data cannot determine (e.g. ``Jp`` with the torques it divides).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from aero_jax.identify import model as M
from aero_jax.identify.logs import Windows

DEFAULT_FIT = ("thrust_scale", "Dp", "Dm", "Jprop")
"""Fitted by default: the thrust per volt, the viscous damping, the centre-of-mass offset
(gravity's torque) and the rotor's time constant, through the propeller inertia ``Jprop``
(which, unlike ``kd``, leaves the rotor's steady-state speed per volt unchanged, so it does
not trade off against ``thrust_scale``)."""


@dataclasses.dataclass(frozen=True)
class FitOptions:
    window_s: float = 3.0
    lead_s: float = 1.5
    holdout_every: int = 4
    """Every ``holdout_every``-th window (in log order) is held out."""
    adam_steps: int = 150
    adam_lr: float = 0.03
    lm_steps: int = 15
    rel_std_limit: float = 0.25
    """``std(z)`` above which a field is not identifiable (25 % relative for log-space fields)."""
    max_windows: int = 400
    substeps: int = 4
    """RK4 sub-steps per period in the fit (the plant's default is 10): compile time grows
    with them, and at 25 ms RK4's error on the 0.15 s rotor lag is ~1e-6 of a step."""


@dataclasses.dataclass
class FitResult:
    specs: tuple
    z: np.ndarray
    l: np.ndarray
    loss: float
    cov: np.ndarray
    """Covariance of ``z`` [P, P] (per-window states marginalised)."""
    curvature: np.ndarray
    """Gauss-Newton matrix ``S`` of ``z`` [P, P]."""
    s2: float
    n_residuals: int
    loss_history: list

    @property
    def std_z(self) -> np.ndarray:
        d = np.diag(self.cov)
        return np.sqrt(np.where(d >= 0, d, np.inf))

    def values(self) -> dict:
        return {s.name: float(s.to_value(jnp.float32(zi))) for s, zi in zip(self.specs, self.z)}

    def stds(self) -> dict:
        """1-sigma of each field in its own unit."""
        return {s.name: abs(s.dvalue_dz(zi)) * sd for s, zi, sd in zip(self.specs, self.z, self.std_z)}


def _residual_fn(model: M.Model, lead: int):
    def one(z, l, u, y, theta_lead, rate0):
        return M.window_residuals(model, z, l, u, y, theta_lead, rate0, lead)

    return one


def fit(model: M.Model, w: Windows, options: FitOptions = FitOptions(), z0=None) -> FitResult:
    """Fit ``model.specs`` to the windows ``w`` (module docstring)."""
    P = len(model.specs)
    one = _residual_fn(model, w.lead)
    data = tuple(jnp.asarray(a) for a in (w.u, w.y, w.theta_lead, w.rate0))
    # Residuals and their Jacobian in one compiled forward-mode pass (P + 2 tangents per
    # window); reverse mode through the unrolled RK4 compiles several times longer.
    both = jax.jacfwd(lambda z, l, *d: (one(z, l, *d),) * 2, argnums=(0, 1), has_aux=True)
    jr = jax.jit(jax.vmap(both, in_axes=(None, 0, 0, 0, 0, 0)))

    def blocks(z, l):
        (jz, jl), r = jr(jnp.asarray(z, jnp.float32), jnp.asarray(l, jnp.float32), *data)
        return tuple(np.asarray(a, np.float64) for a in (r, jz, jl))

    z = np.zeros(P) if z0 is None else np.asarray(z0, np.float64)
    l = np.zeros((w.n, 2))
    history = []
    if options.adam_steps > 0:
        z, l = _adam_stage(blocks, z, l, options, history)
    z, l, loss, r, jz, jl = _lm_stage(blocks, z, l, options, history)
    if not math.isfinite(loss):
        raise FloatingPointError("the simulation of the windows is not finite at the start of the fit")
    S = _schur(jz, jl, r, 0.0)[0]
    n_res = r.size
    dof = max(n_res - P - l.size, 1)
    s2 = 2.0 * loss / dof
    cov = _covariance(S, s2)
    return FitResult(model.specs, z, l, loss, cov, S, s2, n_res, history)


def _adam_stage(blocks, z, l, options: FitOptions, history: list):
    """Stage 1: ``optax.adam`` on the gradient ``J^T r`` (``blocks(z, l) -> (r, jz, jl)``);
    the new ``(z, l)``, each step's loss appended to ``history``."""
    opt = optax.adam(options.adam_lr)
    params = {"z": jnp.asarray(z, jnp.float32), "l": jnp.asarray(l, jnp.float32)}
    state = opt.init(params)
    for _ in range(options.adam_steps):
        r, jz, jl = blocks(params["z"], params["l"])
        history.append(0.5 * float(np.sum(r * r)))
        grad = {
            "z": jnp.asarray(np.einsum("wri,wr->i", jz, r), jnp.float32),
            "l": jnp.asarray(np.einsum("wri,wr->wi", jl, r), jnp.float32),
        }
        updates, state = opt.update(grad, state, params)
        params = optax.apply_updates(params, updates)
    return np.asarray(params["z"], np.float64), np.asarray(params["l"], np.float64)


def _lm_stage(blocks, z, l, options: FitOptions, history: list):
    """Stage 2: Levenberg-Marquardt steps with the per-window states eliminated (Schur); the
    final ``(z, l, loss, r, jz, jl)``, each accepted step's loss appended to ``history``."""
    lam = 1e-3
    r, jz, jl = blocks(z, l)
    loss = 0.5 * float(np.sum(r * r)) if np.all(np.isfinite(r)) else math.inf
    for _ in range(options.lm_steps):
        S, rhs, Hll_inv, Hlz, gl = _schur(jz, jl, r, lam)
        try:
            dz = np.linalg.solve(S, rhs)
        except np.linalg.LinAlgError:
            dz = np.linalg.lstsq(S, rhs, rcond=None)[0]
        dl = -np.einsum("wij,wj->wi", Hll_inv, gl + np.einsum("wij,j->wi", Hlz, dz))
        r_new, jz_new, jl_new = blocks(z + dz, l + dl)
        new = 0.5 * float(np.sum(r_new * r_new)) if np.all(np.isfinite(r_new)) else math.inf
        if new < loss:
            converged = loss - new < 1e-7 * loss
            z, l, loss, r, jz, jl = z + dz, l + dl, new, r_new, jz_new, jl_new
            lam = max(lam / 3.0, 1e-9)
            history.append(loss)
            if converged:
                break
        else:
            lam *= 10.0
            if lam > 1e6:
                break
    return z, l, loss, r, jz, jl


def _covariance(S, s2):
    """``s2 S^-1``, with an infinite variance along (numerically) singular directions."""
    P = S.shape[0]
    if P == 0:
        return np.zeros((0, 0))
    S = 0.5 * (S + S.T)
    lam, vec = np.linalg.eigh(S)
    tiny = lam <= 1e-10 * max(lam.max(), 1e-30)
    inv = np.where(tiny, 0.0, 1.0 / np.where(tiny, 1.0, lam))
    cov = s2 * (vec * inv) @ vec.T
    if np.any(tiny):  # a field with weight in a null direction has no finite variance
        hit = np.any(np.abs(vec[:, tiny]) > 0.05, axis=1)
        cov[np.diag_indices(P)] = np.where(hit, np.inf, np.diag(cov))
    return cov


def _schur(jz, jl, r, lam):
    """Gauss-Newton blocks with the per-window parameters eliminated: ``(S, rhs, Hll^-1, Hlz,
    gl)`` for ``S dz = rhs`` (``lam``: Levenberg-Marquardt damping, relative to the diagonal)."""
    Hzz = np.einsum("wri,wrj->ij", jz, jz)
    Hzl = np.einsum("wri,wrj->wij", jz, jl)
    Hll = np.einsum("wri,wrj->wij", jl, jl)
    gz = np.einsum("wri,wr->i", jz, r)
    gl = np.einsum("wri,wr->wi", jl, r)
    Hzz = Hzz + lam * np.diag(np.diag(Hzz) + 1e-12)
    Hll = Hll + lam * np.einsum("wi,ij->wij", np.einsum("wii->wi", Hll) + 1e-12, np.eye(2))
    Hll_inv = np.linalg.inv(Hll + 1e-12 * np.eye(2))
    Hlz = np.transpose(Hzl, (0, 2, 1))
    S = Hzz - np.einsum("wij,wjk,wkl->il", Hzl, Hll_inv, Hlz)
    rhs = -(gz - np.einsum("wij,wjk,wk->i", Hzl, Hll_inv, gl))
    return S, rhs, Hll_inv, Hlz, gl


def weak_directions(result: FitResult, limit: float) -> list[dict]:
    """Eigen-directions of the curvature along which ``std`` exceeds ``limit`` (in ``z``
    units: relative for log-space fields): ``[{"std": .., "direction": {field: weight}}]``."""
    S = 0.5 * (result.curvature + result.curvature.T)
    lam, vec = np.linalg.eigh(S)
    out = []
    for i in np.argsort(lam):
        std = math.sqrt(result.s2 / lam[i]) if lam[i] > 0 else math.inf
        if std <= limit:
            continue
        v = vec[:, i] * np.sign(vec[np.argmax(np.abs(vec[:, i])), i])
        out.append(
            {"std": std, "direction": {s.name: round(float(c), 3) for s, c in zip(result.specs, v) if abs(c) >= 0.05}}
        )
    return out


def fit_identifiable(base, names, latency, w: Windows, options: FitOptions):
    """Fit ``names``; fix the least determined field at its nominal value and refit while any
    has ``std(z) > options.rel_std_limit``. Returns ``(model, result, first_result,
    not_identifiable)`` (``first_result``: the fit of all requested fields, for its weak
    directions)."""
    names = list(names)
    base = base.replace(substeps=options.substeps)
    fixed = []
    first = None
    while True:
        specs = tuple(M.field_spec(n, base) for n in names)
        model = M.Model(base=base, specs=specs, latency=float(latency))
        z0 = [
            s.to_z(latency) if s.name == M.LATENCY else s.to_z(0.05 * s.scale) if s.kind == "softplus" else 0.0
            for s in specs
        ]
        result = fit(model, w, options, z0=z0)
        first = first or result
        std = np.where(np.isfinite(result.std_z), result.std_z, np.inf)
        if not names or np.all(std <= options.rel_std_limit):
            return model, result, first, fixed
        # The least determined field goes; a field beyond the defaults before a default one
        # (along an exact null direction, e.g. Jp with the torques, any of them would do).
        over = std > options.rel_std_limit
        extra = over & np.array([n not in DEFAULT_FIT for n in names])
        pick = extra if np.any(extra) else over
        worst = int(np.argmax(np.where(pick, std, -1.0)))
        fixed.append({"field": names[worst], "std_z": float(std[worst])})
        names.pop(worst)
        if not names:
            return M.Model(base=base, specs=(), latency=float(latency)), None, first, fixed


def predictions(model: M.Model, z, w: Windows):
    """Free-run and one-step predictions of the windows, from the logged initial pitch and
    smoothed rate: ``(free [n, W+1], one_step [n, W])`` [rad]."""
    z = jnp.asarray(z, jnp.float32)
    lead = w.lead

    @jax.jit
    def run(u, y, theta_lead, rate):
        def one(u, y, tl, rate):
            theta, rotor = M.window_theta(model, z, u, tl, y[0], rate[0], lead)
            return theta, M.one_step(model, z, u, y, rate, rotor, lead)

        return jax.vmap(one)(u, y, theta_lead, rate)

    free, step = run(jnp.asarray(w.u), jnp.asarray(w.y), jnp.asarray(w.theta_lead), jnp.asarray(w.rate))
    return np.asarray(free), np.asarray(step)


def errors_deg(model: M.Model, z, w: Windows) -> dict:
    """RMS free-run and one-step pitch errors over the windows' readings 1..W [deg]."""
    if w.n == 0:
        return {"free_run_rms_deg": math.nan, "one_step_rms_deg": math.nan}
    free, step = predictions(model, z, w)
    e_free = free[:, 1:] - w.y[:, 1:]
    e_step = step - w.y[:, 1:]
    return {
        "free_run_rms_deg": float(np.degrees(np.sqrt(np.mean(e_free**2)))),
        "one_step_rms_deg": float(np.degrees(np.sqrt(np.mean(e_step**2)))),
        "free_run_max_deg": float(np.degrees(np.max(np.abs(e_free)))),
    }
