"""Quanser Aero 2 in its 1-DoF (pitch) configuration: pure JAX dynamics.

Every constant is a field of :class:`Aero2Params` with its unit and source, so a plant
variant (a parameter mismatch, a domain randomisation, a sensitivity sweep) is just other
data: stack the params and ``vmap``.

Sources (see ``docs/plant.md``):

* [P]  Quanser Academic Resources, Aero_2 lab ``aero2_parameters.m`` (digital twin and
  pitch-parameter-estimation folders).
* [M]  Quanser Aero 2 User Manual, Table 2.2 "Quanser Aero 2 System Parameters".
* [A]  Assumption of this project, stated in the README ("Modelling choices").

Model (the structure is inferred from the constants, not read in Quanser's text):

* rotor 0 (speed ``w``, rad/s), driven by ``V_0 = V``::

      Jeq dw/dt = (kt / Rm) (V - km w) - kd w,        Jeq = Jr + Jprop + Jhub

  Rotor 1 is driven by ``V_1 = -V`` and, being identical and starting at rest, always turns at
  ``-w``: one speed is the whole rotor state.
* thrust ``F_i = kt_p * w_i`` forward and ``kt_p * reverse_thrust_ratio * w_i`` in reverse. With
  the rotors in opposition the differential thrust is ``F_0 - F_1 = kt_p (1 + rho) w`` for
  either sign of ``w``.
* pitch::

      Jp theta'' = Dt (F_0 - F_1) - Dp theta' - Mb g Dm sin(theta)

* three properties of a real unit that Quanser's constants leave out, each off by default
  (the defaults are today's plant bit for bit; the README's robustness study varies them):
  ``thrust_scale`` multiplies the thrust per rotor speed; ``dead_zone`` is a motor dead band
  (:func:`effective_voltage`: ``sign(V) max(|V| - dead_zone, 0)``, the static friction of
  brushes and bearings that keeps a rotor still below a few volts, as a hard, continuous band);
  ``pitch_friction`` is Coulomb friction on the pivot (:func:`apply_pitch_friction`: a
  velocity-level projection after each sub-step, so a beam at rest sticks exactly until the
  other torques exceed it).

* the mechanical end stop: after every integrator sub-step the pitch is projected back into
  ``[-end_stop, end_stop]`` and the outward velocity is replaced by ``-restitution`` times
  itself (``restitution = 0``: an inelastic stop, the beam rests on it).

The input is held constant over the sample time (zero-order hold) and integrated with a
fixed-step RK4 with ``substeps`` sub-steps.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from aero_jax.config import knob

_POS = dict(lo=0.0, lo_closed=False, hi_closed=False)  # (0, inf): a physical magnitude
_NONNEG = dict(lo=0.0, hi_closed=False)  # [0, inf)


@struct.dataclass
class Aero2Params:
    """Physical constants of the Aero 2 pitch axis (all floats, so they can be traced)."""

    Jp: float = knob(0.0231, **_POS)
    """Pitch moment of inertia [kg m^2]. [P] (CAD: 23188500.45 g mm^2); [M] gives 2.32e-2."""
    Dp: float = knob(0.008, **_NONNEG)
    """Viscous pitch damping [N m s/rad]. [P]"""
    Mb: float = knob(1.07, **_POS)
    """Body mass [kg]. [P], [M]"""
    Dm: float = knob(2.7e-3, -0.05, 0.05)
    """Centre of gravity below the pivot [m]. [P] (the estimation folder says 2.4e-3;
    [M] gives -2.42 mm on its z-axis, which points up)."""
    Dt: float = knob(0.16743, **_POS)
    """Pivot to rotor centre [m]. [P]; [M] gives 0.168."""
    kt_p: float = knob(0.0006, **_POS)
    """Thrust per rotor speed [N s/rad]: F = kt_p * w. [P]"""
    reverse_thrust_ratio: float = knob(1.0, **_NONNEG)
    """Reverse over forward thrust of a propeller [-]. [A]: 1.0, no source says otherwise."""
    g: float = knob(9.81, **_POS)
    """Gravitational acceleration [m/s^2]."""
    Rm: float = knob(8.4, **_POS)
    """Motor armature resistance [Ohm]. [P], [M]"""
    kt: float = knob(0.042, **_POS)
    """Motor torque constant [N m/A]. [P], [M]"""
    km: float = knob(0.042, **_NONNEG)
    """Motor back-EMF constant [V s/rad]. [P], [M]"""
    kd: float = knob(8e-5, **_NONNEG)
    """Propeller drag on the rotor [N m s/rad]. [P]"""
    Jr: float = knob(4e-6, **_POS)
    """Motor rotor inertia [kg m^2]. [P], [M]"""
    Jprop: float = knob(4e-5, **_NONNEG)
    """Propeller inertia [kg m^2]. [P]"""
    Jhub: float = knob(0.5 * 0.003 * 0.0045**2, **_NONNEG)
    """Hub inertia [kg m^2]: a 3 g disc of radius 4.5 mm, m r^2 / 2. [P]"""
    end_stop: float = knob(math.radians(60.0), 0.0, math.inf, lo_closed=False)
    """Mechanical limit of the pitch travel [rad]. [A]: 60 degrees. Not in any public source;
    the paper's pi/2 termination angle lies beyond it. ``inf`` removes the stop."""
    restitution: float = knob(0.0, 0.0, 1.0)
    """Coefficient of restitution at the end stop [-]. [A]: 0, an inelastic stop."""
    dt: float = knob(0.1, 0.0, 10.0, lo_closed=False)
    """Sample time of the zero-order hold [s]. Paper, Section III."""
    thrust_scale: float = knob(1.0, **_POS)
    """Thrust per volt of this unit relative to Quanser's constants [-]: multiplies ``kt_p``'s
    thrust. [A]: 1.0 (the nominal unit); units differ, and ``python -m aero_jax.identify``
    measures it from a unit's logs."""
    dead_zone: float = knob(0.0, 0.0, 24.0, hi_closed=False)
    """Motor dead band [V]: the rotors see ``sign(V) max(|V| - dead_zone, 0)``. [A]: 0 (none).
    No public source gives it for the Aero 2; brushed DC motors with propellers typically do not
    turn below a few volts (brush and bearing static friction)."""
    pitch_friction: float = knob(0.0, **_NONNEG)
    """Coulomb friction torque on the pitch pivot [N m]. [A]: 0 (none); Quanser's model has
    viscous damping ``Dp`` only."""
    substeps: int = knob(10, 1, 1000, integer=True, static=True)
    """RK4 sub-steps per sample time (static: it sets the loop length)."""

    @property
    def Jeq(self):
        """Rotor-side inertia of one motor with its propeller and hub [kg m^2]."""
        return self.Jr + self.Jprop + self.Jhub


@struct.dataclass
class PlantState:
    """The continuous state of the pitch axis. Fields are scalars (or a leading batch)."""

    theta: jax.Array
    """Pitch [rad], positive nose up (rotor 0 pushing)."""
    theta_dot: jax.Array
    """Pitch rate [rad/s]."""
    rotor: jax.Array
    """Speed of rotor 0 [rad/s]; rotor 1 turns at ``-rotor``."""

    @classmethod
    def at_rest(cls, theta=0.0) -> "PlantState":
        theta = jnp.asarray(theta, jnp.float32)
        return cls(theta=theta, theta_dot=jnp.zeros_like(theta), rotor=jnp.zeros_like(theta))


def derivatives(p: Aero2Params, x: PlantState, voltage) -> PlantState:
    """Right-hand side of the ODE: d/dt of (theta, theta_dot, rotor) under ``voltage`` [V]."""
    # Rotor electro-mechanics with the armature inductance neglected (L/R = 0.14 ms << 0.1 s).
    rotor_dot = ((p.kt / p.Rm) * (voltage - p.km * x.rotor) - p.kd * x.rotor) / p.Jeq
    torque = p.Dt * differential_thrust(p, x.rotor) - p.Dp * x.theta_dot - gravity_torque(p, x.theta)
    return PlantState(theta=x.theta_dot, theta_dot=torque / p.Jp, rotor=rotor_dot)


def differential_thrust(p: Aero2Params, rotor):
    """``F_0 - F_1`` [N] at rotor-0 speed ``rotor`` [rad/s] (rotor 1 at ``-rotor``)."""
    return p.thrust_scale * p.kt_p * (1.0 + p.reverse_thrust_ratio) * rotor


def gravity_torque(p: Aero2Params, theta):
    """Gravity's torque about the pivot [N m], restoring for ``Dm > 0``."""
    return p.Mb * p.g * p.Dm * jnp.sin(theta)


def effective_voltage(p: Aero2Params, voltage):
    """The motor dead band: ``sign(V) max(|V| - dead_zone, 0)`` [V]; ``V`` itself (value and
    gradient, also at V = 0) when ``dead_zone = 0``."""
    if _is_zero(p.dead_zone):
        return voltage  # a concrete 0: no ops at all (they slow XLA's compile of grad programs)
    band = jnp.sign(voltage) * jnp.maximum(jnp.abs(voltage) - p.dead_zone, 0.0)
    return jnp.where(p.dead_zone > 0.0, band, voltage)


def _is_zero(value) -> bool:
    """A concrete (Python or numpy) zero, known at trace time; False for traced values."""
    return isinstance(value, (int, float)) and value == 0.0


def _axpy(a, dx: PlantState, x: PlantState) -> PlantState:
    return jax.tree.map(lambda d, v: v + a * d, dx, x)


def rk4_step(p: Aero2Params, x: PlantState, voltage, h) -> PlantState:
    """One classical Runge-Kutta step of length ``h`` [s] with the input held constant."""
    k1 = derivatives(p, x, voltage)
    k2 = derivatives(p, _axpy(0.5 * h, k1, x), voltage)
    k3 = derivatives(p, _axpy(0.5 * h, k2, x), voltage)
    k4 = derivatives(p, _axpy(h, k3, x), voltage)
    return jax.tree.map(lambda v, a, b, c, d: v + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d), x, k1, k2, k3, k4)


def apply_end_stop(p: Aero2Params, x: PlantState) -> PlantState:
    """Project the pitch onto the travel ``[-end_stop, end_stop]``; reflect outward velocity."""
    over = x.theta > p.end_stop
    under = x.theta < -p.end_stop
    outward = (over & (x.theta_dot > 0)) | (under & (x.theta_dot < 0))
    theta = jnp.clip(x.theta, -p.end_stop, p.end_stop)
    theta_dot = jnp.where(outward, -p.restitution * x.theta_dot, x.theta_dot)
    return dataclasses.replace(x, theta=theta, theta_dot=theta_dot)


def apply_pitch_friction(p: Aero2Params, before: PlantState, x: PlantState, h) -> PlantState:
    """Coulomb friction over one sub-step of length ``h`` [s], applied after the frictionless
    RK4 step from ``before`` to ``x``: the speed loses ``pitch_friction h / Jp`` but does not
    change sign; a beam that was at rest and is at rest again has stuck (its pitch stays).
    With ``pitch_friction = 0`` it returns ``x`` unchanged, bit for bit."""
    if _is_zero(p.pitch_friction):
        return x  # a concrete 0: no ops at all (see effective_voltage)
    loss = p.pitch_friction * h / p.Jp
    speed = jnp.maximum(jnp.abs(x.theta_dot) - loss, 0.0)
    stuck = (speed == 0.0) & (before.theta_dot == 0.0)
    on = p.pitch_friction > 0.0
    theta = jnp.where(on & stuck, before.theta, x.theta)
    theta_dot = jnp.where(on, jnp.sign(x.theta_dot) * speed, x.theta_dot)
    return dataclasses.replace(x, theta=theta, theta_dot=theta_dot)


def step(p: Aero2Params, x: PlantState, voltage) -> PlantState:
    """Advance the plant by one sample time ``p.dt`` under a zero-order-held ``voltage`` [V].

    Pure: ``jit``, ``vmap`` (over states, voltages and params) and ``grad`` pass through.
    The voltage is not clipped here; the formulation clips it to the amplifier's range.
    """
    h = p.dt / p.substeps
    voltage = effective_voltage(p, voltage)  # the dead band acts on the held input

    def substep(x, _):
        return apply_end_stop(p, apply_pitch_friction(p, x, rk4_step(p, x, voltage, h), h)), None

    # Unrolled: the sub-step count is static and small, and the unrolled body lets XLA fuse
    # the whole sample into a few elementwise kernels instead of a loop of tiny ones.
    x, _ = jax.lax.scan(substep, x, None, length=p.substeps, unroll=True)
    return x


def steady_state_voltage(p: Aero2Params, theta):
    """Voltage [V] that holds the beam still at ``theta`` [rad] (static torque balance, without
    pitch friction, which widens it to a band).

    At rest ``w = (kt/Rm) V_eff / (kt km / Rm + kd)``, ``Dt s kt_p (1+rho) w = Mb g Dm sin(theta)``
    and ``V = sign(V_eff) (|V_eff| + dead_zone)`` outside the dead band.
    """
    v_eff = gravity_torque(p, theta) / torque_per_volt(p)
    return jnp.sign(v_eff) * (jnp.abs(v_eff) + p.dead_zone)


def torque_per_volt(p: Aero2Params):
    """Steady-state pivot torque per effective volt [N m / V] (rotor settled, no dead band)."""
    rotor_gain = (p.kt / p.Rm) / (p.kt * p.km / p.Rm + p.kd)  # rad/s per V
    # Multiplied in the order of the original expression, so the classical design is unchanged.
    return p.Dt * p.thrust_scale * p.kt_p * (1.0 + p.reverse_thrust_ratio) * rotor_gain
