"""The differentiable simulation of log windows through :func:`aero_jax.task.plant.step`.

Parameters live in an unconstrained vector ``z [P]`` (one entry per fitted field, see
:class:`FieldSpec`): positive fields in log space relative to their nominal value
(``value = nominal * exp(z)``: ``z`` is a relative change, and curvature in ``z`` gives
relative uncertainties), the dead band and the pivot friction, whose nominal is 0, as
``scale * softplus(z)``, and the actuation latency as ``dt * sigmoid(z)``.

The latency is an input delay inside each period: a voltage written at the start of a period
acts after ``latency`` seconds; until then the previous one still does (what the twin does,
and what a USB round trip does on a real card). One period is two ``plant.step`` calls, of
``latency`` and ``dt - latency`` seconds, or one when the latency is fixed at 0.

Each window is simulated from its own initial state (multiple shooting): the rotor speed, which
no sensor reads, from a lead-in of ``L`` periods of the logged voltage from rest (the rotor's
ODE does not depend on the pitch and forgets its start within about a second); the pitch and
its rate at the window start from per-window parameters ``l [n, 2]``: ``theta0 = y0 +
SIGMA * l0`` and ``rate0 = sg_rate + RATE_SCALE * l1``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from aero_jax.task import plant as plant_lib
from aero_jax.task.plant import Aero2Params, PlantState

SIGMA = 2.0 * math.pi / 2880
"""Residual scale [rad]: one pitch encoder count (0.125 deg). Residuals are in counts."""
RATE_SCALE = 0.1
"""Scale of the per-window rate correction [rad/s]."""

LATENCY = "latency"
"""The pseudo-field of the actuation latency [s] (not an Aero2Params field)."""
_SOFTPLUS_SCALE = {"dead_zone": 1.0, "pitch_friction": 2e-3}
"""Scale of the fields whose nominal is 0: [V] and [N m]."""
_NOT_FITTABLE = {"g", "dt", "end_stop", "restitution", "substeps"}


def fittable_fields() -> list[str]:
    """The names ``--fit`` accepts."""
    names = [f.name for f in dataclasses.fields(Aero2Params) if f.name not in _NOT_FITTABLE]
    return names + [LATENCY]


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    name: str
    kind: str
    """``log``, ``softplus`` or ``sigmoid`` (see the module docstring)."""
    nominal: float
    scale: float

    def to_value(self, z):
        if self.kind == "log":
            return self.nominal * jnp.exp(z)
        if self.kind == "softplus":
            return self.scale * jax.nn.softplus(z)
        return self.scale * jax.nn.sigmoid(z)

    def to_z(self, value: float) -> float:
        if self.kind == "log":
            return math.log(value / self.nominal)
        if self.kind == "softplus":
            x = max(value / self.scale, 1e-6)
            return x + math.log(-math.expm1(-x))
        x = min(max(value / self.scale, 1e-4), 1 - 1e-4)
        return math.log(x / (1 - x))

    def dvalue_dz(self, z: float) -> float:
        """``d value / d z`` (for the uncertainty in the field's own unit)."""
        return float(jax.grad(lambda t: self.to_value(t))(jnp.float32(z)))


def field_spec(name: str, base: Aero2Params) -> FieldSpec:
    """The parameterisation of ``name``; ``ValueError`` naming the valid fields."""
    if name not in fittable_fields():
        raise ValueError(f"--fit: {name!r} is not a field that can be fitted; valid: {', '.join(fittable_fields())}")
    if name == LATENCY:
        return FieldSpec(name, "sigmoid", 0.0, float(base.dt))
    if name in _SOFTPLUS_SCALE:
        return FieldSpec(name, "softplus", float(getattr(base, name)), _SOFTPLUS_SCALE[name])
    nominal = float(getattr(base, name))
    if nominal == 0.0:
        raise ValueError(f"--fit: {name} is 0 in the nominal plant; a relative fit needs a nonzero nominal")
    return FieldSpec(name, "log", nominal, abs(nominal))


@dataclasses.dataclass(frozen=True)
class Model:
    """What the simulation needs besides the data: the nominal plant, the fitted fields and
    the latency when it is not fitted (static)."""

    base: Aero2Params
    specs: tuple
    latency: float = 0.0

    def values(self, z) -> dict:
        """``{name: value}`` of the fitted fields (JAX scalars)."""
        return {s.name: s.to_value(z[i]) for i, s in enumerate(self.specs)}

    def plant_and_latency(self, z):
        vals = self.values(z)
        lat = vals.pop(LATENCY, None)
        p = self.base.replace(**vals) if vals else self.base
        return p, (self.latency if lat is None else lat)


def period(p: Aero2Params, x: PlantState, v_prev, v, latency) -> PlantState:
    """One sample time: ``v_prev`` for ``latency`` [s], then ``v`` (``plant.step`` each)."""
    if isinstance(latency, float) and latency == 0.0:
        return plant_lib.step(p, x, v)
    first = plant_lib.step(p.replace(dt=latency, substeps=2), x, v_prev)
    return plant_lib.step(p.replace(dt=p.dt - latency), first, v)


def window_theta(model: Model, z, u, theta_lead, theta0, rate0, lead: int):
    """``(theta [W+1], rotor [W+1])`` of one window (module docstring); pure JAX.

    One scan over the lead-in and the window (one compiled body: compile time is most of the
    cost here); after the last lead-in period the pitch and its rate are replaced by the
    window's initial values, the rotor speed is kept."""
    p, lat = model.plant_and_latency(z)
    pairs = jnp.stack([u[:-1], u[1:]], axis=-1)
    theta0 = jnp.asarray(theta0, jnp.float32)
    rate0 = jnp.asarray(rate0, jnp.float32)

    def body(x, xs):
        i, vv = xs
        x = period(p, x, vv[0], vv[1], lat)
        start = i == lead - 1
        x = PlantState(
            theta=jnp.where(start, theta0, x.theta), theta_dot=jnp.where(start, rate0, x.theta_dot), rotor=x.rotor
        )
        return x, (x.theta, x.rotor)

    x = PlantState.at_rest(theta_lead)
    _, (theta, rotor) = jax.lax.scan(body, x, (jnp.arange(pairs.shape[0]), pairs))
    return theta[lead - 1 :], rotor[lead - 1 :]


def window_residuals(model: Model, z, l, u, y, theta_lead, rate0, lead: int):
    """Residuals of one window in encoder counts, ``[W+1]``: the initial pitch against its
    reading (``l[0]``) and the simulated against the measured pitch after each period."""
    theta0 = y[0] + SIGMA * l[0]
    theta, _ = window_theta(model, z, u, theta_lead, theta0, rate0 + RATE_SCALE * l[1], lead)
    return jnp.concatenate([l[:1], (theta[1:] - y[1:]) / SIGMA])


def one_step(model: Model, z, u, y, rate, rotor, lead: int):
    """One-period predictions of a window from each measured pitch, its smoothed rate and the
    model's rotor speed: ``theta_pred [W]`` for readings ``1..W``."""
    p, lat = model.plant_and_latency(z)
    v_prev, v = u[lead:-1], u[lead + 1 :]
    x = PlantState(theta=y[:-1], theta_dot=rate[:-1], rotor=rotor[:-1])
    return jax.vmap(lambda xx, a, b: period(p, xx, a, b, lat).theta)(x, v_prev, v)
