"""Tests of aero_jax.env: the paper's task as a functional environment.

Expected values come from hand arithmetic, numpy loops written here, or a second run of the
environment in a configuration where the quantity is known (e.g. no truncation)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.task import env

PROFILE_DEG = np.array([0.0, 5.0, -5.0, 20.0, -20.0, 40.0, -40.0, 0.0])
DEG40 = math.radians(40.0)


@jax.jit
def run(params, state, actions, keys):
    """Step through `actions [T]` with `keys [T]`; returns per-step (pre-step state, outputs)."""

    def body(state, xs):
        a, k = xs
        obs, new, rew, term, trunc, info = env.step(k, state, a, params)
        return new, (state, obs, new, rew, term, trunc, info)

    return jax.lax.scan(body, state, (actions, keys))[1]


SHORT = 64  # every short test runs this many steps (one compile of `run` for all of them)


def run_short(params, state, actions, seed=0):
    """`run` on `actions` padded with zeros to SHORT steps (outputs keep all SHORT steps)."""
    a = np.zeros(SHORT, np.float32)
    a[: len(actions)] = np.asarray(actions, np.float32)
    return run(params, state, jnp.asarray(a), keys(SHORT, seed))


def keys(n, seed=0):
    return jax.random.split(jax.random.PRNGKey(seed), n)


def start(params, seed=0):
    return env.reset(jax.random.PRNGKey(seed), params)


# --------------------------------------------------------------------------------------
# Scaling
# --------------------------------------------------------------------------------------


def test_normalized_observation_and_action():
    p = env.make_params("new_setting")  # both normalised
    obs0, s = start(p)
    theta0, r0 = float(s.plant.theta), float(s.target)
    np.testing.assert_allclose(np.asarray(obs0), [theta0 / (math.pi / 2), 0.0, r0 / (math.pi / 2)], rtol=1e-5)
    actions = jnp.array([0.5, -1.0, 3.0, 0.1])
    pre, obs, new, rew, term, trunc, info = run_short(p, s, actions)
    # action +-1 -> +-24 V; 0.5 -> 12 V; 3 -> clipped to 24 V
    np.testing.assert_allclose(np.asarray(info["voltage"])[:4], [12.0, -24.0, 24.0, 2.4], rtol=1e-6)
    theta = np.asarray(info["theta"], np.float64)
    prev = np.concatenate([[theta0], theta[:-1]])
    expected = np.stack([theta / (math.pi / 2), (theta - prev) / 0.2441, np.asarray(new.target) / (math.pi / 2)], -1)
    np.testing.assert_allclose(np.asarray(obs), expected, rtol=1e-5, atol=1e-7)


def test_raw_observation_and_voltage_box():
    p = env.make_params("baseline")
    obs0, s = start(p)
    np.testing.assert_array_equal(np.asarray(obs0), [0.0, 0.0, 0.0])
    actions = jnp.array([30.0, -100.0, 10.0, -24.0, 0.5])
    pre, obs, new, rew, term, trunc, info = run_short(p, s, actions)
    np.testing.assert_allclose(np.asarray(info["voltage"])[:5], [24.0, -24.0, 10.0, -24.0, 0.5], rtol=1e-6)
    theta = np.asarray(info["theta"], np.float64)
    prev = np.concatenate([[0.0], theta[:-1]])
    np.testing.assert_allclose(np.asarray(obs)[:, 0], theta, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(obs)[:, 1], theta - prev, rtol=1e-5, atol=1e-9)
    # reward -|theta - r| with the target shown when acting (0 in the first profile segment)
    np.testing.assert_allclose(np.asarray(rew), -np.abs(theta), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(info["deviation"]), np.abs(theta), rtol=1e-6)


# --------------------------------------------------------------------------------------
# Targets and initial state
# --------------------------------------------------------------------------------------


def ks_uniform(samples, lo, hi):
    """Kolmogorov-Smirnov distance to the uniform distribution on [lo, hi]."""
    x = np.sort((np.asarray(samples, np.float64) - lo) / (hi - lo))
    n = len(x)
    i = np.arange(1, n + 1)
    return max(np.max(i / n - x), np.max(x - (i - 1) / n))


def test_random_target_redraw_rate_and_range():
    n_env, n_steps = 1000, 200
    # one RK4 sub-step: the dynamics play no part in the target process, and it is 10x cheaper
    p = env.make_params("baseline", random_targets=True, episode_steps=1_000_000, substeps=1)
    _, s = jax.vmap(env.reset, (0, None))(keys(n_env, 1), p)
    k = jax.vmap(lambda kk: jax.random.split(kk, n_steps))(keys(n_env, 2))
    acts = jnp.zeros((n_env, n_steps))
    pre, obs, new, rew, term, trunc, info = jax.vmap(run, (None, 0, 0, 0))(p, s, acts, k)
    before, after = np.asarray(pre.target), np.asarray(new.target)
    assert not np.asarray(trunc).any() and not np.asarray(term).any()
    changed = before != after
    n = changed.size  # 200,000 Bernoulli(0.01) trials: mean 2000, sd sqrt(n p (1-p)) = 44.5
    count = changed.sum()
    assert abs(count - 0.01 * n) < 4.5 * math.sqrt(n * 0.01 * 0.99), count
    drawn = np.concatenate([after[changed], np.asarray(s.target)])  # redraws and reset draws
    assert np.all(np.abs(drawn) <= DEG40 + 1e-6)
    # uniform on +-40 deg: KS distance below the 0.1 % critical value 1.95 / sqrt(n)
    assert ks_uniform(drawn, -DEG40, DEG40) < 1.95 / math.sqrt(len(drawn))
    assert np.max(np.abs(drawn)) > math.radians(39.0)


def profile_expected(t, repeat=True):
    seg = np.asarray(t) // 100
    idx = seg % 8 if repeat else np.minimum(seg, 7)
    return np.deg2rad(PROFILE_DEG[idx])


def test_fixed_profile_over_an_episode():
    p = env.make_params("baseline")
    _, s = start(p)
    pre, obs, new, rew, term, trunc, info = run(p, s, jnp.zeros(1700), keys(1700))
    shown = np.asarray(pre.target)[:900]  # the target in force when step t is taken
    obs = np.asarray(obs)[:900]
    t = np.arange(900)
    # episode of 800 steps, then the profile starts over from 0 after the reset
    np.testing.assert_allclose(shown[:800], profile_expected(t[:800]), rtol=1e-6)
    np.testing.assert_allclose(shown[800:], profile_expected(t[800:] - 800), rtol=1e-6)
    # the observation carries the next target (raw radians in the baseline)
    np.testing.assert_allclose(np.asarray(obs)[:-1, 2], shown[1:], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(pre.time)[:900], np.concatenate([t[:800], t[800:] - 800]))


@pytest.mark.parametrize("repeat", [True, False])
def test_profile_repeat(repeat):
    p = env.make_params("baseline", episode_steps=2000, profile_repeat=repeat)
    _, s = start(p)
    pre, *_ = run(p, s, jnp.zeros(1700), keys(1700))
    t = np.arange(1700)
    np.testing.assert_allclose(np.asarray(pre.target), profile_expected(t, repeat), rtol=1e-6)
    # at 900..999 a repeat shows 5 deg, a hold shows the profile's last value, 0 deg
    assert float(pre.target[950]) == pytest.approx(math.radians(5.0) if repeat else 0.0, abs=1e-7)


def test_initial_pitch_distribution():
    p = env.make_params("baseline", random_initial_pitch=True)
    obs, s = jax.vmap(env.reset, (0, None))(keys(5000, 3), p)
    theta = np.asarray(s.plant.theta, np.float64)
    assert np.all(np.abs(theta) <= DEG40 + 1e-6)
    assert ks_uniform(theta, -DEG40, DEG40) < 1.95 / math.sqrt(len(theta))
    # moments of U(-a, a): mean 0 (sd of the sample mean a/sqrt(3 n) = 0.0057 rad), var a^2/3
    assert abs(theta.mean()) < 4 * DEG40 / math.sqrt(3 * 5000)
    assert theta.var() == pytest.approx(DEG40**2 / 3, rel=0.05)
    # at rest, with a zero velocity in the observation
    assert np.all(np.asarray(s.plant.theta_dot) == 0) and np.all(np.asarray(s.plant.rotor) == 0)
    np.testing.assert_array_equal(np.asarray(obs)[:, 0], np.asarray(s.plant.theta))
    np.testing.assert_array_equal(np.asarray(obs)[:, 1], 0.0)
    # baseline: always 0
    _, s0 = jax.vmap(env.reset, (0, None))(keys(50, 4), env.make_params("baseline"))
    assert np.all(np.asarray(s0.plant.theta) == 0.0)


# --------------------------------------------------------------------------------------
# Reward: action penalty and termination
# --------------------------------------------------------------------------------------


def numpy_penalty(u, window=10, pad_zeros=False):
    out = []
    for t in range(len(u)):
        w = list(u[max(0, t - window + 1) : t + 1])
        if pad_zeros:
            w = [0.0] * (window - len(w)) + w
        out.append(np.std(np.array(w, np.float64)))  # ddof = 0
    return np.array(out)


@pytest.mark.parametrize("pad", [False, True])
def test_action_penalty_against_numpy(pad):
    horizon = 15
    p = env.make_params("baseline", action_penalty=0.25, episode_steps=horizon, penalty_pad_zeros=pad)
    volts = np.random.default_rng(5).uniform(-20, 20, SHORT).astype(np.float32)
    volts[3] = 30.0  # clipped to 24 V: the penalty sees the applied voltage
    volts[20] = -50.0
    _, s = start(p)
    pre, obs, new, rew, term, trunc, info = run_short(p, s, volts)
    u = np.clip(volts, -24, 24) / 24.0
    # the window restarts with each episode (auto-reset after steps 14, 29, 44, 59)
    expected = np.concatenate([numpy_penalty(u[i : i + horizon], 10, pad) for i in range(0, SHORT, horizon)])
    np.testing.assert_allclose(np.asarray(info["penalty"]), expected, atol=2e-6)
    theta, shown = np.asarray(info["theta"], np.float64), np.asarray(pre.target, np.float64)
    np.testing.assert_allclose(np.asarray(rew), -np.abs(theta - shown) - 0.25 * expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(trunc)), [14, 29, 44, 59])


@pytest.mark.parametrize("cap", [math.inf, 7.0])
@pytest.mark.parametrize("preset", ["baseline", "new_setting"])
def test_termination_reward(cap, preset):
    p = env.make_params(
        preset, end_stop=math.inf, termination_remaining_cap=cap, random_initial_pitch=False, random_targets=False
    )
    full = 1.0 if preset == "new_setting" else 24.0
    _, s = start(p)
    pre, obs, new, rew, term, trunc, info = run_short(p, s, np.full(SHORT, full))
    term, theta = np.asarray(term), np.asarray(info["theta"], np.float64)
    assert term.any()
    k = int(np.argmax(term))  # 24 V has no equilibrium: the beam passes pi/2 within ~2 s
    assert abs(theta[k]) >= math.pi / 2 and np.all(np.abs(theta[:k]) < math.pi / 2)
    assert not np.asarray(trunc)[k]
    steps = p.formulation.episode_steps
    remaining = steps - k  # steps from this one to the horizon, this one included
    base = -abs(theta[k] - float(pre.target[k]))
    assert float(rew[k]) == pytest.approx(base * min(remaining, cap), rel=1e-5)
    # the steps before are unscaled
    np.testing.assert_allclose(np.asarray(rew)[:k], -np.abs(theta[:k] - np.asarray(pre.target)[:k]), rtol=1e-5)
    # the environment reset itself: time 0, at rest at the initial pitch (0 here)
    assert int(new.time[k]) == 0 and float(new.plant.theta[k]) == 0.0
    np.testing.assert_array_equal(np.asarray(obs[k]), [0.0, 0.0, 0.0])
    assert float(info["final_observation"][k][0]) * (1.0 if preset == "baseline" else math.pi / 2) == pytest.approx(
        theta[k], rel=1e-5
    )


def test_no_termination_with_default_end_stop():
    p = env.make_params("baseline")
    _, s = start(p)
    pre, obs, new, rew, term, trunc, info = run_short(p, s, np.full(SHORT, 24.0))
    assert not np.asarray(term).any()
    assert np.max(np.asarray(info["theta"])) == pytest.approx(math.radians(60), abs=1e-6)


# --------------------------------------------------------------------------------------
# Auto-reset and flags
# --------------------------------------------------------------------------------------


def test_auto_reset_on_truncation():
    horizon = 5
    p = env.make_params("baseline", episode_steps=horizon, random_initial_pitch=True)
    long = env.make_params("baseline", episode_steps=800, random_initial_pitch=True)
    _, s = start(p)
    acts = jnp.array([5.0, 8.0, -3.0, 12.0, 6.0, 1.0, 2.0])
    pre, obs, new, rew, term, trunc, info = run_short(p, s, acts)
    _, obs_l, new_l, rew_l, term_l, trunc_l, _ = run_short(long, s, acts)
    trunc, term = np.asarray(trunc), np.asarray(term)
    np.testing.assert_array_equal(trunc[:7], [False, False, False, False, True, False, False])
    np.testing.assert_array_equal(np.flatnonzero(trunc), np.arange(4, SHORT, 5))
    assert not term.any() and not np.asarray(trunc_l).any()
    # final_observation = the observation the episode would have continued from
    np.testing.assert_allclose(np.asarray(info["final_observation"])[:5], np.asarray(obs_l)[:5], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(obs)[:4], np.asarray(obs_l)[:4], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(rew)[:5], np.asarray(rew_l)[:5], rtol=1e-6)
    # the returned observation after the timeout is a fresh episode's
    o4 = np.asarray(obs[4])
    assert float(new.time[4]) == 0
    assert o4[0] == float(new.plant.theta[4]) and o4[1] == 0.0 and o4[2] == 0.0
    assert abs(o4[0]) <= DEG40 and o4[0] != float(info["final_observation"][4][0])
    assert float(new.plant.theta_dot[4]) == 0.0 and float(new.plant.rotor[4]) == 0.0
    assert np.all(np.asarray(new.voltage_history[4]) == 0.0)
    # flags are booleans; a truncation needs time to reach the horizon
    assert obs.dtype == jnp.float32 and np.asarray(trunc).dtype == bool and term.dtype == bool
    np.testing.assert_array_equal(np.asarray(pre.time)[:7], [0, 1, 2, 3, 4, 0, 1])


# --------------------------------------------------------------------------------------
# The 15 study arms through one vmapped step
# --------------------------------------------------------------------------------------


def study_arms():
    b, n = "baseline", "new_setting"
    return [
        (b, {}),
        (b, dict(normalize_observation=True, normalize_action=True)),
        (b, dict(normalize_observation=True)),
        (b, dict(normalize_action=True)),
        (b, dict(random_targets=True)),
        (b, dict(episode_steps=1_000_000)),
        (b, dict(random_initial_pitch=True)),
        (n, {}),
        (n, dict(normalize_observation=False, normalize_action=False)),
        (n, dict(normalize_observation=False)),
        (n, dict(normalize_action=False)),
        (n, dict(random_targets=False)),
        (n, dict(episode_steps=800)),
        (n, dict(random_initial_pitch=False)),
        (n, dict(action_penalty=0.25)),
    ]


def test_study_arms_vmapped_equal_per_arm():
    arms = [env.make_params(pr, **kw) for pr, kw in study_arms()]
    assert len(arms) == 15
    f = [a.formulation for a in arms]
    assert f[0].normalize_action is False and f[7].normalize_action is True
    assert f[14].action_penalty == 0.25 and f[12].episode_steps == 800 and f[5].episode_steps == 1_000_000
    stacked = env.stack(arms)
    T = 12
    k_reset = keys(15, 7)
    k_steps = jax.random.split(jax.random.PRNGKey(8), (15, T))
    bounds = np.array([1.0 if a.formulation.normalize_action else 24.0 for a in arms])
    acts = (np.random.default_rng(0).uniform(-1.3, 1.3, (15, T)) * bounds[:, None]).astype(np.float32)

    reset_v = jax.jit(jax.vmap(env.reset))
    step_v = jax.jit(jax.vmap(env.step))
    obs_v, s_v = reset_v(k_reset, stacked)
    outs_v = []
    for t in range(T):
        o, s_v, r, te, tr, info = step_v(k_steps[:, t], s_v, jnp.asarray(acts[:, t]), stacked)
        outs_v.append((o, r, te, tr, info["voltage"], info["penalty"], info["final_observation"]))

    step_1 = jax.jit(env.step)
    for i, a in enumerate(arms):
        obs, s = env.reset(k_reset[i], a)
        np.testing.assert_allclose(np.asarray(obs), np.asarray(obs_v[i]), rtol=1e-6, atol=1e-7)
        for t in range(T):
            o, s, r, te, tr, info = step_1(k_steps[i, t], s, acts[i, t], a)
            got = (o, r, te, tr, info["voltage"], info["penalty"], info["final_observation"])
            for x, y in zip(got, outs_v[t]):
                np.testing.assert_allclose(
                    np.asarray(x), np.asarray(y[i]), rtol=1e-5, atol=1e-6, err_msg=f"arm {i} step {t}"
                )
    # the arms really differ: the normalised arms see other observations than the raw ones
    assert not np.allclose(np.asarray(outs_v[-1][0][0]), np.asarray(outs_v[-1][0][1]))


def test_jit_equals_no_jit():
    step_j = jax.jit(env.step)
    for preset in ("baseline", "new_setting+action_penalty"):
        p = env.make_params(preset)
        _, s = env.reset(jax.random.PRNGKey(0), p)
        s = step_j(jax.random.PRNGKey(1), s, 0.3, p)[1]  # a non-trivial state (moving, history)
        k = jax.random.PRNGKey(2)
        eager = env.step(k, s, -0.8, p)
        jitted = step_j(k, s, -0.8, p)
        for x, y in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------


def test_unknown_preset_lists_valid_names():
    with pytest.raises(ValueError) as e:
        env.make_params("basline")
    msg = str(e.value)
    assert "basline" in msg and "baseline" in msg and "new_setting" in msg


def test_unknown_field_lists_valid_names():
    with pytest.raises(ValueError) as e:
        env.make_params("baseline", episode_step=10)
    msg = str(e.value)
    assert "episode_step" in msg and "episode_steps" in msg and "action_penalty" in msg and "Jp" in msg


@pytest.mark.parametrize(
    "field, value, fragments",
    [
        ("episode_steps", -5, ["episode_steps", "[1,"]),
        ("episode_steps", 0, ["episode_steps", "[1,"]),
        ("target_redraw_prob", 1.5, ["target_redraw_prob", "[0, 1]"]),
        ("target_redraw_prob", -0.1, ["target_redraw_prob", "[0, 1]"]),
        ("max_voltage", 30.0, ["max_voltage", "24"]),
        ("restitution", 2.0, ["restitution", "[0, 1]"]),
    ],
)
def test_out_of_range_names_field_and_range(field, value, fragments):
    with pytest.raises(ValueError) as e:
        env.make_params("baseline", **{field: value})
    for frag in fragments:
        assert frag in str(e.value), (frag, str(e.value))


def test_initial_pitch_range_beyond_end_stop():
    with pytest.raises(ValueError) as e:
        env.make_params("new_setting", initial_pitch_range_deg=70.0)  # end stop 60 deg
    assert "initial_pitch_range" in str(e.value) and "60" in str(e.value)
    with pytest.raises(ValueError) as e:
        env.make_params("baseline", end_stop_deg=30.0)  # the 40 deg targets lie beyond
    assert "end_stop" in str(e.value)
    # inside the travel: fine
    assert env.make_params(
        "new_setting", initial_pitch_range_deg=50.0
    ).formulation.initial_pitch_range == pytest.approx(math.radians(50))


@pytest.mark.parametrize("field", ["Jp", "Dp", "kt_p", "velocity_scale", "action_penalty"])
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_non_finite_constant(field, value):
    with pytest.raises(ValueError) as e:
        env.make_params("baseline", **{field: value})
    assert field in str(e.value)


def test_end_stop_inf_allowed_and_deg_overrides():
    p = env.make_params("baseline", end_stop=math.inf)
    assert math.isinf(p.plant.end_stop)
    p = env.make_params("baseline", end_stop_deg=50.0)
    assert p.plant.end_stop == pytest.approx(math.radians(50))


@pytest.mark.parametrize("field", ["end_stop", "termination_remaining_cap"])
def test_nan_rejected_where_inf_is_allowed(field):
    with pytest.raises(ValueError) as e:
        env.make_params("baseline", **{field: math.nan})
    assert field in str(e.value)
    env.make_params("baseline", **{field: math.inf})  # inf is a meaningful value here
