"""Quanser Aero 2 in its 1-DoF (pitch) configuration: pure JAX dynamics.

Every constant is a field of :class:`Aero2Params` with its unit and source, so a plant
variant (a parameter mismatch, a domain randomisation, a sensitivity sweep) is just other
data: stack the params and ``vmap``.

Sources (see ``../shared/reference/aero2-plant.md``):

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

* the mechanical end stop: after every integrator sub-step the pitch is projected back into
  ``[-end_stop, end_stop]`` and the outward velocity is replaced by ``-restitution`` times
  itself (``restitution = 0``: an inelastic stop, the beam rests on it).

The input is held constant over the sample time (zero-order hold) and integrated with a
fixed-step RK4 with ``substeps`` sub-steps.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Aero2Params:
    """Physical constants of the Aero 2 pitch axis (all floats, so they can be traced)."""

    Jp: float = 0.0231
    """Pitch moment of inertia [kg m^2]. [P] (CAD: 23188500.45 g mm^2); [M] gives 2.32e-2."""
    Dp: float = 0.008
    """Viscous pitch damping [N m s/rad]. [P]"""
    Mb: float = 1.07
    """Body mass [kg]. [P], [M]"""
    Dm: float = 2.7e-3
    """Centre of gravity below the pivot [m]. [P] (the estimation folder says 2.4e-3;
    [M] gives -2.42 mm on its z-axis, which points up)."""
    Dt: float = 0.16743
    """Pivot to rotor centre [m]. [P]; [M] gives 0.168."""
    kt_p: float = 0.0006
    """Thrust per rotor speed [N s/rad]: F = kt_p * w. [P]"""
    reverse_thrust_ratio: float = 1.0
    """Reverse over forward thrust of a propeller [-]. [A]: 1.0, no source says otherwise."""
    g: float = 9.81
    """Gravitational acceleration [m/s^2]."""
    Rm: float = 8.4
    """Motor armature resistance [Ohm]. [P], [M]"""
    kt: float = 0.042
    """Motor torque constant [N m/A]. [P], [M]"""
    km: float = 0.042
    """Motor back-EMF constant [V s/rad]. [P], [M]"""
    kd: float = 8e-5
    """Propeller drag on the rotor [N m s/rad]. [P]"""
    Jr: float = 4e-6
    """Motor rotor inertia [kg m^2]. [P], [M]"""
    Jprop: float = 4e-5
    """Propeller inertia [kg m^2]. [P]"""
    Jhub: float = 0.5 * 0.003 * 0.0045**2
    """Hub inertia [kg m^2]: a 3 g disc of radius 4.5 mm, m r^2 / 2. [P]"""
    end_stop: float = math.radians(60.0)
    """Mechanical limit of the pitch travel [rad]. [A]: 60 degrees. Not in any public source;
    the paper's pi/2 termination angle lies beyond it. ``inf`` removes the stop."""
    restitution: float = 0.0
    """Coefficient of restitution at the end stop [-]. [A]: 0, an inelastic stop."""
    dt: float = 0.1
    """Sample time of the zero-order hold [s]. Paper, Section III."""
    substeps: int = struct.field(pytree_node=False, default=10)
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
    differential_thrust = p.kt_p * (1.0 + p.reverse_thrust_ratio) * x.rotor  # F_0 - F_1 [N]
    torque = p.Dt * differential_thrust - p.Dp * x.theta_dot - p.Mb * p.g * p.Dm * jnp.sin(x.theta)
    return PlantState(theta=x.theta_dot, theta_dot=torque / p.Jp, rotor=rotor_dot)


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
    return x.replace(theta=theta, theta_dot=theta_dot)


def step(p: Aero2Params, x: PlantState, voltage) -> PlantState:
    """Advance the plant by one sample time ``p.dt`` under a zero-order-held ``voltage`` [V].

    Pure: ``jit``, ``vmap`` (over states, voltages and params) and ``grad`` pass through.
    The voltage is not clipped here; the formulation clips it to the amplifier's range.
    """
    h = p.dt / p.substeps

    def substep(x, _):
        return apply_end_stop(p, rk4_step(p, x, voltage, h)), None

    # Unrolled: the sub-step count is static and small, and the unrolled body lets XLA fuse
    # the whole sample into a few elementwise kernels instead of a loop of tiny ones.
    x, _ = jax.lax.scan(substep, x, None, length=p.substeps, unroll=True)
    return x


def steady_state_voltage(p: Aero2Params, theta):
    """Voltage [V] that holds the beam still at ``theta`` [rad] (static torque balance).

    At rest ``w = (kt/Rm) V / (kt km / Rm + kd)`` and ``Dt kt_p (1+rho) w = Mb g Dm sin(theta)``.
    """
    rotor_gain = (p.kt / p.Rm) / (p.kt * p.km / p.Rm + p.kd)  # rad/s per V
    torque_per_volt = p.Dt * p.kt_p * (1.0 + p.reverse_thrust_ratio) * rotor_gain
    return p.Mb * p.g * p.Dm * jnp.sin(theta) / torque_per_volt
