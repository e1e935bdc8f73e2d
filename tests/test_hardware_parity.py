"""The host side computes what the JAX side computes: policy, plant, observations, rewards.

* ``NumpyPolicy`` equals ``networks.action_mean`` / ``networks.value``;
* the twin's numpy plant equals ``plant.step`` (float32 tolerance), end stop included, and its
  latency is exactly "the voltage applied k steps late";
* ``HostEnv`` (the formulation with ``xp=numpy``) on a backend that steps the JAX plant gives
  the observations, rewards and flags of ``env.step_with_noise`` on the same actions and
  uniforms; on the numpy twin (ideal sensors) the trajectory agrees to float32 drift.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.hardware.backend import Reading
from aero_jax.hardware.host_env import Device, HostEnv
from aero_jax.hardware.policy_np import NumpyPolicy, to_numpy
from aero_jax.hardware.realtime import FakeClock
from aero_jax.hardware.safety import SafetyConfig
from aero_jax.hardware.sim import NumpyPlant, SimBackend, SimConfig
from aero_jax.learner import networks
from aero_jax.task import env as env_lib
from aero_jax.task import plant


class _NullEvents:
    def __call__(self, event, level=None, **fields):
        pass


def _random_params(seed=0):
    """The structure of ``networks.init_policy`` (from ``eval_shape``: the orthogonal init
    itself is slow outside jit) filled with scaled Gaussians, so that every layer matters."""
    shapes = jax.eval_shape(lambda k: networks.init_policy(k, (64, 64)), jax.random.PRNGKey(0))
    leaves, tree = jax.tree.flatten(shapes)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
    leaves = [jax.random.normal(k, x.shape) / math.sqrt(x.shape[0]) for x, k in zip(leaves, keys)]
    return jax.tree.unflatten(tree, leaves)


def test_numpy_policy_equals_jax():
    params = _random_params()
    obs = jax.random.uniform(jax.random.PRNGKey(5), (257, 3), minval=-1.5, maxval=1.5)
    pol = NumpyPolicy(to_numpy(params))
    np.testing.assert_allclose(pol.mean(np.asarray(obs)), networks.action_mean(params, obs), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pol.value(np.asarray(obs)), networks.value(params, obs), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(pol.std, jnp.exp(params["log_std"]), rtol=1e-6)
    # one observation at a time, as the loop calls it
    np.testing.assert_allclose(pol.mean(np.asarray(obs[3])), networks.action_mean(params, obs[3]), rtol=1e-5, atol=1e-6)


def _states(n, seed=0):
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-1.1, 1.1, n)
    theta[: n // 8] = math.radians(59.9) * np.sign(rng.standard_normal(n // 8))  # next to the stop
    theta_dot = rng.uniform(-4.0, 4.0, n)
    rotor = rng.uniform(-450.0, 450.0, n)
    voltage = rng.uniform(-24.0, 24.0, n)
    return theta, theta_dot, rotor, voltage


def test_numpy_plant_equals_jax_plant_step():
    p = env_lib.make_params("baseline").plant
    theta, theta_dot, rotor, voltage = _states(400)
    x = plant.PlantState(
        theta=jnp.asarray(theta, jnp.float32),
        theta_dot=jnp.asarray(theta_dot, jnp.float32),
        rotor=jnp.asarray(rotor, jnp.float32),
    )
    ref = jax.jit(jax.vmap(plant.step, (None, 0, 0)))(p, x, jnp.asarray(voltage, jnp.float32))
    nplant = NumpyPlant(p)
    # Start the numpy plant from the float32-rounded state, so only the step itself differs.
    got = np.array(
        [
            nplant.step((float(np.float32(a)), float(np.float32(b)), float(np.float32(c))), float(np.float32(v)))
            for a, b, c, v in zip(theta, theta_dot, rotor, voltage)
        ]
    )
    np.testing.assert_allclose(got[:, 0], ref.theta, rtol=1e-5, atol=2e-6)
    np.testing.assert_allclose(got[:, 1], ref.theta_dot, rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(got[:, 2], ref.rotor, rtol=1e-5, atol=2e-4)
    assert np.any(np.isclose(np.abs(got[:, 0]), math.radians(60.0), rtol=0, atol=1e-7)), "end stop exercised"


def test_numpy_plant_with_other_params_and_no_end_stop():
    p = env_lib.make_params("baseline", end_stop=math.inf, reverse_thrust_ratio=0.6, Jp=0.03).plant
    theta, theta_dot, rotor, voltage = _states(64, seed=3)
    x = plant.PlantState(
        theta=jnp.asarray(theta, jnp.float32),
        theta_dot=jnp.asarray(theta_dot, jnp.float32),
        rotor=jnp.asarray(rotor, jnp.float32),
    )
    ref = jax.vmap(plant.step, (None, 0, 0))(p, x, jnp.asarray(voltage, jnp.float32))
    nplant = NumpyPlant(p)
    got = np.array(
        [
            nplant.step((float(np.float32(a)), float(np.float32(b)), float(np.float32(c))), float(np.float32(v)))
            for a, b, c, v in zip(theta, theta_dot, rotor, voltage)
        ]
    )
    np.testing.assert_allclose(got[:, 0], ref.theta, rtol=1e-5, atol=2e-6)


def test_twin_latency_is_k_steps_late():
    """latency_s = 0.1 with the fake clock: the pitch sequence is the JAX plant's under the
    voltages shifted by one step (the first step gets 0 V)."""
    p = env_lib.make_params("baseline").plant
    clock = FakeClock()
    sim = SimBackend(p, clock, SimConfig.ideal(latency_s=0.1, watchdog_timeout=0))
    sim.open()
    sim.enable()
    volts = np.random.default_rng(0).uniform(-10, 10, 40)
    got = []
    for k, v in enumerate(volts):
        sim.write_voltage(v)
        clock.sleep_until((k + 1) * 0.1)
        got.append(sim.read().pitch)
    step = jax.jit(plant.step)
    x = plant.PlantState.at_rest(0.0)
    ref = []
    for v in np.concatenate([[0.0], volts[:-1]]):
        x = step(p, x, jnp.float32(v))
        ref.append(float(x.theta))
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-6)


# --------------------------------------------------------------------------------------
# HostEnv against env.step_with_noise
# --------------------------------------------------------------------------------------


class JaxPlantBackend:
    """A backend whose physics is ``plant.step`` itself (float32): each read advances one
    sample time under the last voltage written, so only the formulation code differs."""

    name = "jax-plant"

    def __init__(self, p, theta0=0.0):
        self.p = p
        self.x = plant.PlantState.at_rest(theta0)
        self.v = 0.0
        self.n = 0
        self._step = jax.jit(plant.step)

    def open(self):
        pass

    def enable(self):
        pass

    def disable(self):
        self.v = 0.0

    def close(self):
        pass

    def write_voltage(self, v):
        self.v = float(v)

    def read(self):
        if self.n > 0:  # the first read is the pose at start-up
            self.x = self._step(self.p, self.x, jnp.float32(self.v))
        self.n += 1
        return Reading(pitch=float(self.x.theta), stamp=float(self.n))


def _jax_trajectory(ep, actions, noises):
    step = jax.jit(env_lib.step_with_noise)
    obs, state = env_lib.reset_with_noise(jnp.asarray(noises[0]), ep)
    out = {
        "obs0": np.asarray(obs),
        "obs": [],
        "reward": [],
        "terminated": [],
        "truncated": [],
        "voltage": [],
        "penalty": [],
        "final": [],
    }
    for a, n in zip(actions, noises[1:]):
        obs, state, r, term, trunc, info = step(jnp.asarray(n), state, jnp.float32(a), ep)
        out["obs"].append(np.asarray(obs))
        out["final"].append(np.asarray(info["final_observation"]))
        out["reward"].append(float(r))
        out["terminated"].append(bool(term))
        out["truncated"].append(bool(trunc))
        out["voltage"].append(float(info["voltage"]))
        out["penalty"].append(float(info["penalty"]))
    return out


def _host_trajectory(backend, ep, actions, noises, safety=None):
    it = iter(noises)
    clock = FakeClock()
    safety = safety or SafetyConfig(pitch_limit=math.pi / 2, stuck_steps=0)
    device = Device(backend, clock, safety, None, _NullEvents())
    out = {"obs": [], "reward": [], "terminated": [], "truncated": [], "voltage": [], "penalty": []}
    with device:
        env = HostEnv(device, ep, noise=lambda: np.asarray(next(it), np.float32))
        out["obs0"] = env.start_episode(settle=None)
        for a in actions:
            res = env.step(np.float32(a))
            out["obs"].append(res.obs)
            for k in ("reward", "terminated", "truncated", "voltage", "penalty"):
                out[k].append(getattr(res, k))
            if res.done:
                break
    return out


CASES = {
    # raw volts (actions beyond the Box are clipped), fixed profile, truncation at step 120
    "baseline": (dict(episode_steps=120), 30.0),
    # normalised, random targets (redraws happen: uniforms below 0.01 are planted), penalty 0.25
    "new_setting+action_penalty": ({}, 1.3),
}


@pytest.mark.parametrize("preset", list(CASES))
def test_host_env_equals_jax_env_on_the_same_trajectory(preset):
    overrides, amplitude = CASES[preset]
    ep = env_lib.make_params(preset, **overrides)
    n = 120
    rng = np.random.default_rng(1)
    actions = (rng.uniform(-amplitude, amplitude, n)).astype(np.float32)
    noises = rng.random((n + 1, env_lib.NOISE_DIM), dtype=np.float32)
    noises[0, 2] = 0.5  # reset pitch uniform_in(range, 0.5) = 0: the device starts at rest at 0
    noises[10::25, 0] = 0.001  # force target redraws in the random-target formulation
    ref = _jax_trajectory(ep, actions, noises)
    host = _host_trajectory(JaxPlantBackend(ep.plant), ep, actions, noises)

    assert len(host["obs"]) == n
    np.testing.assert_allclose(host["obs0"], ref["obs0"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(host["voltage"], ref["voltage"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(host["penalty"], ref["penalty"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(host["reward"], ref["reward"], rtol=1e-5, atol=1e-6)
    assert host["terminated"] == ref["terminated"]
    assert host["truncated"] == ref["truncated"]
    # Host obs are the final observations (SB3's auto-reset is the training loop's job).
    np.testing.assert_allclose(np.array(host["obs"]), np.array(ref["final"]), rtol=1e-5, atol=1e-6)
    if preset == "baseline":
        assert host["truncated"][-1] and not any(host["truncated"][:-1])
    else:
        targets = np.array(ref["final"])[:, 2]
        assert len(np.unique(np.round(targets, 6))) > 3, "target redraws were exercised"
        assert max(host["penalty"]) > 0.1, "the action penalty was exercised"


def test_host_env_on_the_numpy_twin_tracks_the_jax_env():
    """The whole host path on the twin with ideal sensors: equal up to float32 drift."""
    ep = env_lib.make_params("new_setting+action_penalty")
    n = 150
    rng = np.random.default_rng(2)
    actions = rng.uniform(-0.6, 0.6, n).astype(np.float32)
    noises = rng.random((n + 1, env_lib.NOISE_DIM), dtype=np.float32)
    noises[0, 2] = 0.5
    ref = _jax_trajectory(ep, actions, noises)
    clock = FakeClock()  # one clock for the twin's physics and the Device's deadlines
    sim = SimBackend(ep.plant, clock, SimConfig.ideal(watchdog_timeout=0))
    it = iter(noises)
    device = Device(sim, clock, SafetyConfig(pitch_limit=math.pi / 2, stuck_steps=0), None, _NullEvents())
    rewards, obs = [], []
    with device:
        env = HostEnv(device, ep, noise=lambda: np.asarray(next(it), np.float32))
        env.start_episode(settle=None)
        # Device.__enter__ held 0 V for one period at rest at 0: the JAX reset state exactly.
        for a in actions:
            res = env.step(a)
            rewards.append(res.reward)
            obs.append(res.obs)
    np.testing.assert_allclose(np.array(obs), np.array(ref["final"]), rtol=1e-4, atol=2e-5)
    np.testing.assert_allclose(rewards, ref["reward"], rtol=1e-4, atol=2e-5)
