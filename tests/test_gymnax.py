"""The gymnax environment: step-for-step equality with aero_jax.env on the same key, its spaces,
a vmap over stacked formulations, gymnax's ``max_steps_in_episode``, and rejax's PPO on it (as
rejax's documentation shows it, default evaluation included, and with aero_jax's callback)."""

import math

import numpy as np
import pytest

pytest.importorskip("gymnax")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from gymnax.environments import environment as gx_environment  # noqa: E402
from gymnax.environments import spaces as gx_spaces  # noqa: E402

from aero_jax import env as env_lib  # noqa: E402
from aero_jax import gymnax as aero_gymnax  # noqa: E402


def _unpack(out):
    """``(obs, state, reward, terminated, truncated, done, info)`` from either gymnax API."""
    if aero_gymnax.STEP_RETURNS_TRUNCATED:
        obs, state, reward, terminated, truncated, info = out
        done = terminated | truncated
    else:
        obs, state, reward, done, info = out
        terminated, truncated = info["terminated"], info["truncated"]
    return obs, state, reward, terminated, truncated, done, info


# Jitted like the gymnax env's step, so that both are the same XLA computation and agree to the
# bit (eager op-by-op dispatch rounds a few intermediates differently, ~1e-7 relative).
_ref_step = jax.jit(env_lib.step)


def _assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_is_a_gymnax_environment_and_make_mirrors_gymnax_make():
    env, params = aero_gymnax.make("new_setting", action_penalty=0.25)
    assert isinstance(env, gx_environment.Environment)
    assert isinstance(params, env_lib.EnvParams)
    assert params.formulation.action_penalty == 0.25 and params.formulation.normalize_action
    assert env.default_params is params
    assert env.num_actions == 1 and env.name == "Aero2Pitch-v0"
    with pytest.raises(ValueError, match="unknown field"):
        aero_gymnax.make("baseline", no_such_knob=1)
    # gymnax's step is detected from the installed base class, not assumed.
    assert aero_gymnax.STEP_RETURNS_TRUNCATED == hasattr(gx_environment.Environment, "is_truncated")


def test_steps_match_functional_env_on_the_same_key():
    """Same key in, same trajectory out, through two truncations: the gymnax env is env.py."""
    params = env_lib.make_params(
        "baseline", episode_steps=4, random_targets=True, random_initial_pitch=True, target_redraw_prob=0.5
    )
    env = aero_gymnax.Aero2Pitch("baseline", episode_steps=4)  # default params differ on purpose
    _step_env = jax.jit(env.step_env)
    key = jax.random.key(3)
    key, k0 = jax.random.split(key)
    obs, state = env.reset(k0, params)
    ref_obs, ref_state = env_lib.reset(k0, params)
    _assert_trees_equal((obs, state), (ref_obs, ref_state))
    np.testing.assert_array_equal(env.get_obs(state, params), obs)

    dones = []
    for t in range(10):
        key, k = jax.random.split(key)
        volts = 6.0 * math.sin(t)
        # gymnax trainers pass shape (1,); aero_jax takes (); both reach the same step.
        out = env.step(k, state, jnp.array([volts]), params)
        g_obs, g_state, g_rew, g_term, g_trunc, g_done, info = _unpack(out)
        r_obs, r_state, r_rew, r_term, r_trunc, r_info = _ref_step(k, ref_state, jnp.float32(volts), params)
        _assert_trees_equal((g_obs, g_state, g_rew, g_term, g_trunc), (r_obs, r_state, r_rew, r_term, r_trunc))
        assert bool(g_done) == bool(r_term | r_trunc)
        np.testing.assert_array_equal(info["final_observation"], r_info["final_observation"])
        assert bool(info["terminated"]) == bool(r_term) and bool(info["truncated"]) == bool(r_trunc)
        # Reward by hand: -|theta - r| with r the target shown when acting (no penalty here).
        np.testing.assert_allclose(float(g_rew), -abs(float(info["theta"]) - float(state.target)), rtol=1e-6)
        np.testing.assert_allclose(float(info["deviation"]), -float(g_rew), rtol=1e-6)
        assert float(info["voltage"]) == pytest.approx(volts, rel=1e-6)
        scalar = _unpack(env.step(k, state, jnp.float32(volts), params))
        # step_env's flag is what gymnax's own step resets on: done (< 1.0) or terminated (>= 1.0).
        flag = _step_env(k, state, jnp.array([volts]), params)[3]
        assert bool(flag) == bool(r_term if aero_gymnax.STEP_RETURNS_TRUNCATED else r_term | r_trunc)
        _assert_trees_equal(scalar[:5], (g_obs, g_state, g_rew, g_term, g_trunc))
        dones.append(bool(g_done))
        state, ref_state = g_state, r_state
    # episode_steps=4: truncations after steps 4 and 8, each followed by a fresh episode.
    assert dones == [False, False, False, True] * 2 + [False, False]
    assert int(state.time) == 2


def test_termination_is_done_and_step_env_is_step_no_reset():
    # A 3 deg pitch limit at full voltage ends the episode within a few steps.
    params = env_lib.make_params(
        "baseline", pitch_limit_deg=3.0, target_range_deg=1.0, profile=[0.0], initial_pitch_range_deg=1.0
    )
    env = aero_gymnax.Aero2Pitch()
    step_env, step_no_reset = jax.jit(env.step_env), jax.jit(env_lib.step_no_reset)
    _, state = env.reset(jax.random.key(0), params)
    for t in range(30):
        k = jax.random.key(100 + t)
        raw = step_env(k, state, jnp.array([24.0]), params)
        ref = step_no_reset(jax.random.uniform(k, (env_lib.NOISE_DIM,)), state, jnp.float32(24.0), params)
        _assert_trees_equal(raw[:3], ref[:3])
        # gymnax < 1.0 resets on step_env's flag, so it must carry the truncation too.
        expected_flag = ref[3] if aero_gymnax.STEP_RETURNS_TRUNCATED else ref[3] | ref[4]
        assert bool(raw[3]) == bool(expected_flag)
        _, next_state, _, terminated, _, done, info = _unpack(env.step(k, state, jnp.array([24.0]), params))
        if bool(done):
            break
        state = next_state
    assert bool(terminated) and bool(info["terminated"]) and not bool(info["truncated"])
    assert abs(float(info["theta"])) >= math.radians(3.0)
    assert int(next_state.time) == 0  # auto-reset


@pytest.mark.parametrize(
    "preset, overrides, bound",
    [
        ("baseline", {}, 24.0),
        ("new_setting", {}, 1.0),
        ("new_setting", {"normalize_action": False}, 24.0),
        ("baseline", {"normalize_action": True, "max_voltage": 12.0}, 1.0),
        ("baseline", {"max_voltage": 12.0}, 12.0),
    ],
)
def test_spaces(preset, overrides, bound):
    env, params = aero_gymnax.make(preset, **overrides)
    space = env.action_space(params)
    assert isinstance(space, gx_spaces.Box) and space.shape == (1,)
    # Python floats: rejax keeps the bounds in a flax module that jit hashes.
    assert type(space.low) is float and type(space.high) is float
    assert (space.low, space.high) == (-bound, bound)
    obs_space = env.observation_space(params)
    assert isinstance(obs_space, gx_spaces.Box) and obs_space.shape == (3,)
    # Independent bounds: the gymnasium wrapper's numpy computation (when gymnasium is present).
    aero_gym = pytest.importorskip("aero_jax.gym")
    np.testing.assert_allclose(np.asarray(obs_space.high), aero_gym.observation_bounds(params), rtol=1e-6)
    obs, _ = env.reset(jax.random.key(1), params)
    assert bool(obs_space.contains(obs)) and bool(space.contains(space.sample(jax.random.key(2))))
    # Inside jit the params are traced and the bounds are arrays of the same value.
    high = jax.jit(lambda p: env.action_space(p).high)(params)
    assert float(high) == bound


def test_vmap_over_stacked_formulations():
    """Two formulations as data through one vmapped reset and step, each equal to its own run."""
    plist = [env_lib.make_params("baseline"), env_lib.make_params("new_setting")]
    stacked = env_lib.stack(plist)
    env = aero_gymnax.Aero2Pitch()
    keys = jax.random.split(jax.random.key(5), 2)
    obs, state = jax.vmap(env.reset)(keys, stacked)
    actions = jnp.array([[12.0], [0.5]])  # 12 V raw; 0.5 of the normalised Box = 12 V
    out = _unpack(jax.vmap(env.step)(keys, state, actions, stacked))
    for i, p in enumerate(plist):
        r_obs, r_state = env_lib.reset(keys[i], p)
        np.testing.assert_allclose(obs[i], r_obs, rtol=1e-6)
        ref = env_lib.step(keys[i], r_state, actions[i, 0], p)
        np.testing.assert_allclose(out[0][i], ref[0], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(out[2][i], ref[2], rtol=1e-5, atol=1e-7)
        assert float(out[6]["voltage"][i]) == pytest.approx(12.0)
    assert out[0].shape == (2, 3) and out[2].shape == (2,)


@pytest.mark.slow
def test_rejax_ppo_trains_a_few_iterations():
    rejax = pytest.importorskip("rejax")
    if aero_gymnax.STEP_RETURNS_TRUNCATED:
        pytest.skip("rejax 0.1.x unpacks gymnax < 1.0's five-element step")
    env, params = aero_gymnax.make("baseline", episode_steps=16, random_targets=True)
    num_envs, num_steps = 2, 8
    algo = rejax.PPO.create(
        env=env,
        env_params=params,
        num_envs=num_envs,
        num_steps=num_steps,
        num_epochs=2,
        num_minibatches=2,
        total_timesteps=2 * num_envs * num_steps,
        eval_freq=2 * num_envs * num_steps,
        skip_initial_evaluation=True,
        agent_kwargs={"activation": "tanh", "hidden_layer_sizes": (8, 8)},
    )
    # The callback for another number or length of evaluation episodes (default: rejax's own).
    algo = algo.replace(eval_callback=aero_gymnax.rejax_eval_callback(num_seeds=4))
    rng = jax.random.key(0)
    ts, (lengths, returns) = jax.jit(algo.train)(rng)
    assert int(ts.global_step) == 2 * num_envs * num_steps  # two PPO iterations
    assert lengths.shape[-1] == returns.shape[-1] and np.all(np.isfinite(np.asarray(returns)))
    assert np.all((np.asarray(lengths) >= 1) & (np.asarray(lengths) <= 16))
    assert np.all(np.asarray(returns) < 0)  # -|theta - r| summed: never positive, here nonzero
    trained = jax.tree.leaves(ts.actor_ts.params)
    initial = jax.tree.leaves(algo.init_state(rng).actor_ts.params)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in trained)
    assert any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(trained, initial))


def test_params_carry_gymnax_max_steps_in_episode():
    """rejax's default evaluation reads ``env_params.max_steps_in_episode``: the horizon capped
    at the paper's 800-step evaluation; concrete, traced and stacked alike."""
    from aero_jax.task.evaluation import EVAL_STEPS

    assert EVAL_STEPS == 800
    for preset, overrides, expected in [
        ("new_setting", {}, 800),
        ("baseline", {}, 800),
        ("baseline", {"episode_steps": 16}, 16),
    ]:
        env, params = aero_gymnax.make(preset, **overrides)
        assert isinstance(params, aero_gymnax.Aero2PitchParams) and isinstance(params, env_lib.EnvParams)
        assert params.max_steps_in_episode == expected and type(params.max_steps_in_episode) is int
        assert int(jax.jit(lambda p: p.max_steps_in_episode)(params)) == expected
        # The same leaves as make_params gives: every aero_jax function takes them.
        plain = env_lib.make_params(preset, **overrides)
        _assert_trees_equal(params, plain)
        _assert_trees_equal(aero_gymnax.Aero2PitchParams.of(plain), params)
    stacked = env_lib.stack([aero_gymnax.make("baseline", episode_steps=16)[1], aero_gymnax.make("new_setting")[1]])
    np.testing.assert_array_equal(stacked.max_steps_in_episode, [16, 800])
    # replace (as aero_jax.task.evaluation.eval_params does) keeps the type.
    assert isinstance(params.replace(plant=params.plant), aero_gymnax.Aero2PitchParams)


@pytest.mark.slow
def test_rejax_as_its_documentation_shows():
    """The README's lines, budgets made tiny: rejax's own default evaluation (128 episodes of
    ``max_steps_in_episode`` steps) runs on the New setting without any aero_jax callback."""
    pytest.importorskip("rejax")
    if hasattr(gx_environment.Environment, "is_truncated"):
        pytest.skip("rejax 0.1.x unpacks gymnax < 1.0's five-element step")
    # --- the README's lines (only the budgets differ) ---
    import jax
    from rejax import PPO

    from aero_jax import gymnax as aero_gymnax

    env, params = aero_gymnax.make("new_setting")
    algo = PPO.create(
        env=env,
        env_params=params,
        total_timesteps=128,
        num_envs=2,
        num_steps=32,
        num_epochs=2,
        num_minibatches=2,
        eval_freq=64,
    )
    train_state, (lengths, returns) = jax.jit(algo.train)(jax.random.PRNGKey(0))
    # --- end ---
    assert int(train_state.global_step) == 128
    # Evaluations at steps 0, 64 and 128, each rejax's 128 episodes of the capped 800 steps (the
    # New setting's horizon is 1,000,000 steps and its pitch limit is never reached).
    assert lengths.shape == returns.shape == (3, 128)
    np.testing.assert_array_equal(np.asarray(lengths), 800)
    assert np.all(np.isfinite(np.asarray(returns))) and np.all(np.asarray(returns) < 0)
