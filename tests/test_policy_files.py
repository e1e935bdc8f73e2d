"""A loaded policy is something you can use: ``LoadedPolicy.act`` (volts) and ``predict`` (SB3's
signature) against a hand-written forward pass on hand-made weights and against the
evaluation's own deterministic policy on a real saved policy; the loaded env params are the
evaluation's."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.learner import ppo
from aero_jax.learner.policy_files import DeployedMap, LoadedPolicy, load_policy, save_policies
from aero_jax.task import env as env_lib
from aero_jax.task import evaluation

# Hand-made weights of a 3-2-1 actor: small enough to write the forward pass out by hand, a
# head large enough that some observations saturate the action Box.
W0 = [[0.5, -1.0], [2.0, 0.25], [-0.75, 1.5]]
B0 = [0.1, -0.2]
W1 = [30.0, -20.0]
B1 = 0.5

ARMS = {  # name -> (preset, overrides): every combination of the two scalings
    "baseline": ("baseline", {}),
    "new_setting": ("new_setting", {}),
    "obs_norm_12V": ("baseline", {"normalize_observation": True, "max_voltage": 12.0}),
    "act_norm": ("baseline", {"normalize_action": True}),
}


def _hand_params():
    return {
        "actor": {
            "Dense_0": {"kernel": np.array(W0, np.float32), "bias": np.array(B0, np.float32)},
            "Dense_1": {"kernel": np.array(W1, np.float32)[:, None], "bias": np.array([B1], np.float32)},
        },
        "critic": {},
        "log_std": np.array([math.log(0.5)], np.float32),
    }


def _hand_policy(arm):
    preset, overrides = ARMS[arm]
    train = env_lib.make_params(preset, **overrides)
    return LoadedPolicy(
        params=_hand_params(),
        env_params=evaluation.eval_params(train),
        arm=arm,
        seed=0,
        hidden=(2,),
        train_env_params=train,
    )


def _by_hand(obs, preset, overrides):
    """The deployed map written out in Python floats (float64), scalar by scalar."""
    f = env_lib.make_params(preset, **overrides).formulation
    norm_obs, norm_act, vmax = f.normalize_observation, f.normalize_action, f.max_voltage
    theta, omega, r = (float(v) for v in obs)
    if norm_obs:
        theta, omega, r = theta / (math.pi / 2), omega / 0.2441, r / (math.pi / 2)
    x = (theta, omega, r)
    h = [math.tanh(B0[j] + sum(x[i] * W0[i][j] for i in range(3))) for j in range(2)]
    mean = B1 + sum(h[j] * W1[j] for j in range(2))
    bound = 1.0 if norm_act else vmax
    action = min(max(mean, -bound), bound)
    return action * (vmax if norm_act else 1.0), action, mean


def _random_obs(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-1.1, 1.1, n), rng.uniform(-0.3, 0.3, n), rng.uniform(-0.8, 0.8, n)], axis=-1).astype(
        np.float32
    )


@pytest.mark.parametrize("arm", sorted(ARMS))
def test_act_and_predict_equal_a_hand_written_forward_pass(arm):
    policy = _hand_policy(arm)
    obs = _random_obs(200)
    expected = np.array([_by_hand(o, *ARMS[arm]) for o in obs])  # volts, action, mean
    volts = policy.act(obs)
    assert volts.shape == (200,) and volts.dtype == np.float32
    np.testing.assert_allclose(volts, expected[:, 0], rtol=1e-5, atol=2e-5)
    vmax = policy.env_params.formulation.max_voltage
    assert np.all(np.abs(volts) <= vmax)
    # The head saturates the Box for some observations and not for others.
    assert np.any(np.abs(expected[:, 2]) > (1 if policy.deployed.normalize_action else vmax))
    assert np.any(np.abs(volts) < 0.9 * vmax)
    # One observation in, a scalar out; a list works as well as an array.
    one = policy.act(list(obs[3]))
    assert one.shape == () and one == pytest.approx(volts[3], rel=1e-6, abs=1e-6)

    action, state = policy.predict(obs)
    assert action.shape == (200, 1) and state is None
    np.testing.assert_allclose(action[:, 0], expected[:, 1], rtol=1e-5, atol=2e-5)
    single, state = policy.predict(obs[3], state="s", episode_start=np.array([True]))
    assert single.shape == (1,) and state == "s" and single[0] == pytest.approx(action[3, 0], rel=1e-6, abs=1e-6)


def test_loaded_env_params_are_the_evaluations():
    policy = _hand_policy("new_setting")
    assert policy.train_env_params.formulation.episode_steps == 1_000_000
    f = policy.env_params.formulation
    assert f.episode_steps == evaluation.EVAL_STEPS == 800
    assert not f.random_targets and not f.random_initial_pitch and f.action_penalty == 0.0
    assert f.normalize_action and f.normalize_observation  # the arm's own scaling


def test_predict_stochastic_is_seeded_and_has_the_policys_std():
    policy = _hand_policy("baseline")
    obs = np.zeros((20000, 3), np.float32)
    obs[:, 2] = -0.05  # a mean well inside the Box: the clip does not touch the samples
    mean = policy.predict(obs)[0][:, 0]
    assert np.ptp(mean) == 0 and abs(mean[0]) < 20
    a1 = policy.predict(obs, deterministic=False)[0][:, 0]
    policy.set_random_seed(7)
    a2 = policy.predict(obs, deterministic=False)[0][:, 0]
    policy.set_random_seed(7)
    a3 = policy.predict(obs, deterministic=False)[0][:, 0]
    np.testing.assert_array_equal(a2, a3)
    assert not np.array_equal(a1, a2)
    assert np.std(a2) == pytest.approx(0.5, rel=0.03) and np.mean(a2) == pytest.approx(mean[0], abs=0.02)
    # The same run's policy loaded twice draws the same actions (the generator is seeded by the seed).
    np.testing.assert_array_equal(_hand_policy("baseline").predict(obs, deterministic=False)[0][:, 0], a1)


@pytest.mark.parametrize("bad", [np.zeros(2), np.zeros((4, 2)), np.zeros((2, 2, 3)), 1.0])
def test_act_refuses_other_shapes(bad):
    policy = _hand_policy("baseline")
    with pytest.raises(ValueError, match=r"expected \[3\] or \[N, 3\]"):
        policy.act(bad)
    with pytest.raises(ValueError, match=r"expected \[3\] or \[N, 3\]"):
        policy.predict(bad)


def test_deployed_map_checks_the_layers():
    params = _hand_params()
    ep = env_lib.make_params("baseline")
    del params["actor"]["Dense_1"]
    with pytest.raises(ValueError, match="head has 2 outputs"):
        DeployedMap.of(params, ep)
    params["actor"]["Dense_2"] = params["actor"]["Dense_0"]
    with pytest.raises(ValueError, match="expected actor layers"):
        DeployedMap.of(params, ep)


# --------------------------------------------------------------------------------------
# A real saved policy against the evaluation
# --------------------------------------------------------------------------------------

SAVED_ARMS = ["baseline", "new_setting", "obs_norm_12V"]
TOL_V = 5e-5
"""act against the evaluation [V]: float32 rounding (XLA's tanh is off by up to 4 ulp, numpy's
by 1.4); measured 6.7e-6 V here, 1.3e-5 V over the 150 trained policies of the reference study
(tests/test_export.py's TOL_V)."""
N_SEEDS = 2
HIDDEN = (8, 8)


@pytest.fixture(scope="module")
def saved(tmp_path_factory, pd_policies):
    # About 4 deg on the profile, saturating on the large steps (a freshly initialised head
    # outputs ~0.01 of the Box and holds the beam at 0); the head's weights (<= 15 V per unit)
    # of a trained policy's order: float32 rounding in the hidden layers reaches the volts times them.
    out = tmp_path_factory.mktemp("policies")
    specs = {arm: {"preset": ARMS[arm][0], "overrides": ARMS[arm][1]} for arm in SAVED_ARMS}
    formulations = [env_lib.make_params(ARMS[a][0], **ARMS[a][1]).formulation for a in SAVED_ARMS]
    save_policies(out, pd_policies(formulations, N_SEEDS, HIDDEN), SAVED_ARMS, specs, N_SEEDS, HIDDEN)
    return out


def _raw_observations(trace):
    """The raw observations (theta, theta - theta_prev, r) the evaluation showed at each step,
    rebuilt from its trace (it starts at rest at 0 deg)."""
    theta = np.asarray(trace.theta, np.float32)
    before = np.concatenate([[0.0], theta[:-1]]).astype(np.float32)
    prev = np.concatenate([[0.0, 0.0], theta[:-2]]).astype(np.float32)
    return np.stack([before, before - prev, np.asarray(trace.target, np.float32)], axis=-1)


_rollout = jax.jit(lambda params, ep: evaluation.rollout(ppo.deterministic_policy(params), ep))


@pytest.mark.parametrize("arm", SAVED_ARMS)
def test_act_is_the_evaluations_voltage(saved, arm):
    policy = load_policy(saved, arm, 1)
    assert policy.arm == arm and policy.seed == 1 and policy.hidden == HIDDEN
    assert policy.env_params.formulation.episode_steps == 800
    trace = _rollout(jax.tree.map(jnp.asarray, policy.params), policy.train_env_params)
    obs = _raw_observations(trace)
    volts = np.asarray(trace.voltage)
    assert not bool(np.any(trace.crashed))
    # The policy does something: it moves the beam, and saturates at times.
    vmax = policy.env_params.formulation.max_voltage
    assert np.ptp(np.asarray(trace.theta)) > math.radians(5) and np.max(np.abs(volts)) == pytest.approx(vmax)
    assert evaluation.metrics(trace, policy.env_params).deviation_deg < 10.0  # tracks (0 V all along: 16.25 deg)
    diff = np.max(np.abs(policy.act(obs) - volts))
    assert diff <= TOL_V, diff
    # One step at a time, as a control loop calls it.
    assert all(abs(float(policy.act(o)) - v) <= TOL_V for o, v in zip(obs[::97], volts[::97]))
    # predict is in action units: volts / max_voltage when the arm normalizes actions.
    action, _ = policy.predict(obs)
    gain = vmax if policy.env_params.formulation.normalize_action else 1.0
    np.testing.assert_allclose(action[:, 0] * gain, volts, atol=TOL_V)
    # Evaluating the loaded env params gives the same run (they are the evaluation's).
    again = _rollout(jax.tree.map(jnp.asarray, policy.params), policy.env_params)
    np.testing.assert_array_equal(np.asarray(again.voltage), volts)
