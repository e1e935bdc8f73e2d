"""The gymnasium wrapper: registration, spaces, the env checker, and step-for-step equality with
the functional environment it wraps."""

import math
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.utils.seeding import np_random  # noqa: E402

import aero_jax.gym as aero_gym  # noqa: E402
from aero_jax.task import env as env_lib  # noqa: E402


@pytest.mark.parametrize(
    "preset, overrides, bound",
    [
        ("baseline", {}, 24.0),
        ("new_setting", {}, 1.0),
        ("new_setting", {"normalize_action": False}, 24.0),
        ("new_setting+action_penalty", {}, 1.0),
    ],
)
def test_make_and_spaces(preset, overrides, bound):
    env = gymnasium.make(aero_gym.ENV_ID, preset=preset, **overrides)
    # The formulation truncates itself (no TimeLimit wrapper); the spec says where.
    assert env.spec.max_episode_steps == {"baseline": 800}.get(preset, 1_000_000)
    assert "TimeLimit" not in str(env)
    assert env.action_space.shape == (1,) and env.action_space.dtype == np.float32
    np.testing.assert_array_equal(env.action_space.high, [bound])
    np.testing.assert_array_equal(env.action_space.low, [-bound])
    assert env.observation_space.shape == (3,) and env.observation_space.dtype == np.float32
    obs, info = env.reset(seed=0)
    assert obs.shape == (3,) and obs.dtype == np.float32 and info == {}
    assert env.unwrapped.params.formulation.normalize_action == (bound == 1.0)


def test_unknown_override_is_an_error():
    with pytest.raises(ValueError, match="unknown field"):
        gymnasium.make(aero_gym.ENV_ID, preset="baseline", no_such_knob=1)


@pytest.mark.parametrize("preset", ["baseline", "new_setting+action_penalty"])
def test_check_env_passes(preset):
    env = gymnasium.make(aero_gym.ENV_ID, preset=preset)
    with warnings.catch_warnings():
        # The +-24 V Box of the Baseline is the paper's formulation; the checker's advice to
        # normalise it is the point of the study, not a defect.
        warnings.filterwarnings("ignore", message=".*symmetric and normalized space.*")
        check_env(env.unwrapped)


def test_matches_functional_env_step_for_step():
    """Same uniforms in, same trajectory out, through a truncation: the gym env is env.py."""
    params = env_lib.make_params("baseline", episode_steps=60, random_targets=True, random_initial_pitch=True)
    genv = aero_gym.Aero2PitchEnv(params=params)
    rng, _ = np_random(7)  # the generator gymnasium builds for reset(seed=7)
    obs, _ = genv.reset(seed=7)
    j_obs, j_state = env_lib.reset_with_noise(rng.random(env_lib.NOISE_DIM, dtype=np.float32), params)
    np.testing.assert_array_equal(obs, np.asarray(j_obs))
    j_step = jax.jit(env_lib.step_with_noise)
    for t in range(60):
        action = np.array([12.0 * math.sin(0.3 * t) + 2.0], np.float32)
        obs, reward, terminated, truncated, info = genv.step(action)
        j_obs, j_state, j_rew, j_term, j_trunc, j_info = j_step(
            rng.random(env_lib.NOISE_DIM, dtype=np.float32), j_state, jnp.float32(action[0]), params
        )
        np.testing.assert_allclose(obs, np.asarray(j_info["final_observation"]), rtol=0, atol=1e-6)
        assert reward == pytest.approx(float(j_rew), abs=1e-6)
        assert (terminated, truncated) == (bool(j_term), bool(j_trunc))
        assert info["voltage"] == pytest.approx(float(j_info["voltage"]))
        assert info["theta"] == pytest.approx(float(j_info["theta"]), abs=1e-6)
    assert truncated and not terminated
    # No auto-reset: the state is the one the last step reached, not a fresh episode's.
    assert int(genv.state.time) == 60
    assert float(genv.state.plant.theta) == pytest.approx(float(obs[0]), abs=1e-7)
    # ... while the functional env did reset (time 0), as documented in env.py.
    assert int(j_state.time) == 0


def test_termination_returns_the_pre_reset_observation():
    """Without the end stop a full +24 V drives the beam through pi/2: terminated, scaled reward."""
    env = aero_gym.Aero2PitchEnv("baseline", end_stop=math.inf)
    env.reset(seed=0)
    for t in range(200):  # noqa: B007 (t is read after the loop)
        obs, reward, terminated, truncated, info = env.step(np.array([24.0], np.float32))
        if terminated:
            break
    assert terminated and not truncated
    assert obs[0] >= math.pi / 2  # raw radians in the Baseline: the pitch that ended it
    assert float(env.state.plant.theta) == pytest.approx(float(obs[0]))
    steps_left = 800 - t
    assert reward == pytest.approx(-info["deviation"] * steps_left, rel=1e-5)


def test_sb3_accepts_the_env():
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sb3_check_env(aero_gym.Aero2PitchEnv("new_setting"), warn=False)
    assert sb3 is not None
