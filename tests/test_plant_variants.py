"""The plant properties a real unit adds (dead band, thrust per volt, pivot friction), checked
against hand-worked static balances, and the defaults that leave the plant unchanged."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.hardware.sim import NumpyPlant
from aero_jax.task import plant
from aero_jax.task.plant import Aero2Params, PlantState

# Hand-worked from Quanser's constants (aero2_parameters.m), independent of plant.py:
# rotor speed per volt at rest w/V = (kt/Rm) / (kt km / Rm + kd) = 0.005 / 0.00029 rad/s/V,
# pivot torque per volt Dt * kt_p * (1 + 1) * w/V, gravity torque Mb g Dm sin(theta).
W_PER_V = (0.042 / 8.4) / (0.042 * 0.042 / 8.4 + 8e-5)
TORQUE_PER_V = 0.16743 * 0.0006 * 2.0 * W_PER_V  # 3.464e-3 N m / V
GRAVITY = 1.07 * 9.81 * 2.7e-3  # 2.834e-2 N m


def settle(p: Aero2Params, voltage: float, seconds: float = 60.0, theta0: float = 0.0) -> PlantState:
    """The state after ``seconds`` at a constant voltage, from rest."""
    run = jax.jit(
        lambda p, x: jax.lax.fori_loop(
            0, int(round(seconds / 0.1)), lambda _, x: plant.step(p, x, jnp.float32(voltage)), x
        )
    )
    return run(p, PlantState.at_rest(theta0))


def test_hand_worked_constants_agree_with_the_plant():
    assert float(plant.torque_per_volt(Aero2Params())) == pytest.approx(TORQUE_PER_V, rel=1e-6)


@pytest.mark.parametrize("dead_zone, voltage", [(1.0, 3.0), (2.0, 3.5), (1.0, -2.5)])
def test_static_pitch_under_a_dead_band(dead_zone, voltage):
    # Outside the band the motors see |V| - dead_zone: sin(theta) = TPV (|V| - dz) sign(V) / (Mb g Dm).
    x = settle(Aero2Params(dead_zone=dead_zone), voltage)
    want = math.asin(math.copysign(TORQUE_PER_V * (abs(voltage) - dead_zone), voltage) / GRAVITY)
    assert float(x.theta) == pytest.approx(want, abs=2e-4)
    assert abs(float(x.theta_dot)) < 1e-4


@pytest.mark.parametrize("voltage", [0.5, 0.99, -0.99])
def test_inside_the_dead_band_nothing_moves(voltage):
    x = settle(Aero2Params(dead_zone=1.0), voltage, seconds=10.0)
    assert float(x.theta) == 0.0 and float(x.rotor) == 0.0


def test_thrust_scale_scales_the_static_torque():
    x = settle(Aero2Params(thrust_scale=0.7), 3.0)
    assert float(x.theta) == pytest.approx(math.asin(0.7 * TORQUE_PER_V * 3.0 / GRAVITY), abs=2e-4)


def test_break_away_voltage_with_pitch_friction():
    # At theta = 0 gravity is 0, so the beam breaks away where the settled thrust torque exceeds
    # the Coulomb torque: V_b = Fc / TPV. Below it the beam sticks exactly at 0.
    friction = 0.01
    v_break = friction / TORQUE_PER_V  # 2.887 V
    p = Aero2Params(pitch_friction=friction)
    below = settle(p, 0.97 * v_break, seconds=20.0)
    assert float(below.theta) == 0.0 and float(below.theta_dot) == 0.0
    above = settle(p, 1.05 * v_break, seconds=60.0)
    # It moves, and comes to rest inside the friction band around the static balance:
    # |TPV V - Mb g Dm sin(theta)| <= Fc.
    residual = TORQUE_PER_V * 1.05 * v_break - GRAVITY * math.sin(float(above.theta))
    assert float(above.theta) > math.radians(0.3)
    assert abs(residual) <= friction * (1 + 1e-3)
    assert float(above.theta_dot) == 0.0


def test_friction_decelerates_a_free_swing_faster():
    free = settle(Aero2Params(), 0.0, seconds=3.0, theta0=math.radians(30))
    rubbed = settle(Aero2Params(pitch_friction=0.005), 0.0, seconds=3.0, theta0=math.radians(30))
    assert abs(float(rubbed.theta)) < abs(float(free.theta)) or abs(float(rubbed.theta_dot)) < abs(
        float(free.theta_dot)
    )


def test_default_properties_leave_the_plant_unchanged_bit_for_bit():
    # The defaults must reproduce the plant without the new terms exactly (the committed studies).
    p = Aero2Params()
    x = PlantState(theta=jnp.float32(0.3), theta_dot=jnp.float32(-0.7), rotor=jnp.float32(40.0))
    v = jnp.float32(-5.5)
    h = p.dt / p.substeps

    def reference(p, x, v):  # plant.step as it was before these properties existed
        def substep(x, _):
            return plant.apply_end_stop(p, plant.rk4_step(p, x, v, h)), None

        return jax.lax.scan(substep, x, None, length=p.substeps, unroll=True)[0]

    got, want = jax.jit(plant.step)(p, x, v), jax.jit(reference)(p, x, v)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


@pytest.mark.parametrize(
    "fields",
    [
        dict(dead_zone=1.5),
        dict(thrust_scale=0.8),
        dict(pitch_friction=0.004),
        dict(dead_zone=0.7, pitch_friction=0.002, thrust_scale=1.2),
    ],
)
def test_numpy_twin_follows_the_jax_plant(fields):
    p = Aero2Params(**fields)
    twin = NumpyPlant(p)
    x_np = (0.1, 0.0, 0.0)
    x = PlantState(*(jnp.float32(v) for v in x_np))
    step = jax.jit(plant.step)
    for k in range(60):
        v = 6.0 * math.sin(0.2 * k)
        x_np = twin.step(x_np, v)
        x = step(p, x, jnp.float32(v))
    assert float(x.theta) == pytest.approx(x_np[0], abs=2e-4)
