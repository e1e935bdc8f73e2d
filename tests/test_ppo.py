"""Tests of aero_jax.learner.ppo and aero_jax.learner.networks against SB3's semantics
(docs/ppo-semantics.md), with numpy references written here.

The training tests use tiny shapes (64-step rollouts, 8-unit layers, one RK4 sub-step in the
plant): none of the semantics checked depends on the defaults, and the compile time does.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from aero_jax.learner import networks, ppo
from aero_jax.learner.networks import MLP
from aero_jax.learner.ppo import Batch, PPOConfig
from aero_jax.task import env

GAMMA, LAM = 0.99, 0.95
LOG_2PI = math.log(2 * math.pi)


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------


def test_defaults_are_sb3s():
    c = PPOConfig.from_defaults()
    assert (c.n_steps, c.batch_size, c.n_epochs, c.hidden, c.eval_freq) == (2048, 64, 10, (64, 64), 10_000)
    assert c.total_timesteps == 1_000_000
    assert (c.learning_rate, c.gamma, c.gae_lambda, c.clip_range) == (3e-4, 0.99, 0.95, 0.2)
    assert (c.ent_coef, c.vf_coef, c.max_grad_norm, c.adam_eps, c.log_std_init) == (0.0, 0.5, 0.5, 1e-5, 0.0)


def test_n_iterations_rounds_up_like_sb3():
    # SB3 learns while num_timesteps < total: ceil(1e6 / 2048) = ceil(488.28) = 489 rollouts
    c = PPOConfig()
    assert c.n_iterations == 489 and c.steps_per_run == 489 * 2048 == 1_001_472
    assert PPOConfig(total_timesteps=2048 * 2).n_iterations == 2
    assert PPOConfig(total_timesteps=2048 * 2 + 1).n_iterations == 3
    assert c.n_minibatches == 32


# --------------------------------------------------------------------------------------
# GAE
# --------------------------------------------------------------------------------------


def sb3_gae(rewards, values, episode_starts, last_values, dones, gamma, lam):
    """RolloutBuffer.compute_returns_and_advantage, loop structure as in SB3 (float64).
    episode_starts[t] = 1 if obs t starts an episode; `dones` = done after the last step."""
    T = len(rewards)
    adv = np.zeros(T)
    last_gae_lam = 0.0
    for step in reversed(range(T)):
        if step == T - 1:
            next_non_terminal = 1.0 - dones
            next_values = last_values
        else:
            next_non_terminal = 1.0 - episode_starts[step + 1]
            next_values = values[step + 1]
        delta = rewards[step] + gamma * next_values * next_non_terminal - values[step]
        last_gae_lam = delta + gamma * lam * next_non_terminal * last_gae_lam
        adv[step] = last_gae_lam
    return adv, adv + values


def test_gae_by_hand():
    # r = [1, 1], V = [0.5, 0.5], V_last = 0.5, no dones:
    # delta_1 = 1 + 0.99*0.5 - 0.5 = 0.995 = A_1; delta_0 = 0.995,
    # A_0 = 0.995 + 0.99*0.95*0.995 = 1.9307975; returns = A + V
    adv, ret = ppo.compute_gae(
        jnp.array([1.0, 1.0]), jnp.array([0.5, 0.5]), jnp.array([False, False]), jnp.array(0.5), GAMMA, LAM
    )
    np.testing.assert_allclose(np.asarray(adv), [1.9307975, 0.995], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ret), [2.4307975, 1.495], rtol=1e-6)


@pytest.mark.parametrize("last_done", [False, True])
def test_gae_against_sb3_loop(last_done):
    rng = np.random.default_rng(1)
    T = 12
    rewards = rng.normal(size=T)
    values = rng.normal(size=T)
    v_final_trunc = 3.0  # V(terminal observation) of the truncated episode
    dones = np.zeros(T, bool)
    dones[3] = True  # termination: no bootstrap
    dones[7] = True  # truncation: its reward was bootstrapped by collect_rollout
    rewards[7] += GAMMA * v_final_trunc
    dones[-1] = last_done
    last_value = 1.7
    episode_starts = np.concatenate([[1.0], dones[:-1]]).astype(float)  # SB3's buffer layout
    adv_ref, ret_ref = sb3_gae(rewards, values, episode_starts, last_value, float(dones[-1]), GAMMA, LAM)
    adv, ret = ppo.compute_gae(
        jnp.asarray(rewards, jnp.float32),
        jnp.asarray(values, jnp.float32),
        jnp.asarray(dones),
        jnp.asarray(last_value, jnp.float32),
        GAMMA,
        LAM,
    )
    np.testing.assert_allclose(np.asarray(adv), adv_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), ret_ref, rtol=1e-5, atol=1e-5)
    # at a done step the advantage is the one-step r - V: nothing flows across episodes
    for t in (3, 7):
        assert float(adv[t]) == pytest.approx(rewards[t] - values[t], rel=1e-5, abs=1e-5)
    if last_done:  # the value after the rollout is then irrelevant
        adv2, _ = ppo.compute_gae(
            jnp.asarray(rewards, jnp.float32),
            jnp.asarray(values, jnp.float32),
            jnp.asarray(dones),
            jnp.float32(-100.0),
            GAMMA,
            LAM,
        )
        np.testing.assert_allclose(np.asarray(adv2), np.asarray(adv))


# --------------------------------------------------------------------------------------
# Loss and optimiser
# --------------------------------------------------------------------------------------


def test_normalize_advantages_uses_ddof1():
    # [1,2,3,4]: mean 2.5, unbiased std sqrt(5/3) = 1.2909944 (ddof=0 would be 1.1180340)
    got = np.asarray(ppo.normalize_advantages(jnp.array([1.0, 2.0, 3.0, 4.0])))
    np.testing.assert_allclose(got, np.array([-1.5, -0.5, 0.5, 1.5]) / 1.2909944, rtol=1e-6)


def linear_params(actor_k, actor_b, critic_k, critic_b, log_std):
    """Single-layer (linear) actor and critic: mean = obs @ k + b, V = obs @ kc + bc."""
    f = lambda x: jnp.asarray(x, jnp.float32)
    return {
        "actor": {"Dense_0": {"kernel": f(actor_k).reshape(3, 1), "bias": f([actor_b])}},
        "critic": {"Dense_0": {"kernel": f(critic_k).reshape(3, 1), "bias": f([critic_b])}},
        "log_std": f([log_std]),
    }


def hand_batch():
    # actor: mean = 0.5 obs_0 + 0.1, std 0.5; critic: V = obs_1 + 0.5
    params = linear_params([0.5, 0, 0], 0.1, [0, 1, 0], 0.5, math.log(0.5))
    obs = np.array([[0.0, 0.0, 3.0], [1.0, 0.5, -3.0], [-1.0, -1.0, 7.0], [2.0, 2.0, 1.0]])
    # means [0.1, 0.6, -0.4, 1.1]; actions chosen so z = (a - mean)/std = [0, 1, 0, -2]
    actions = np.array([[0.1], [1.1], [-0.4], [0.1]])
    # log pi = -z^2/2 - log 0.5 - log(2 pi)/2 = -z^2/2 - 0.2257913
    logp = -0.5 * np.array([0.0, 1.0, 0.0, 4.0]) - math.log(0.5) - 0.5 * LOG_2PI
    ratios = np.array([1.0, 1.5, 0.7, 1.1])
    batch = Batch(
        obs=jnp.asarray(obs, jnp.float32),
        actions=jnp.asarray(actions, jnp.float32),
        old_log_probs=jnp.asarray(logp - np.log(ratios), jnp.float32),
        advantages=jnp.array([1.0, 2.0, -1.0, -2.0]),
        returns=jnp.array([1.0, 1.0, 0.5, 0.5]),
    )
    return params, batch


def test_ppo_loss_hand_batch():
    params, batch = hand_batch()
    config = PPOConfig(ent_coef=0.01)
    loss, aux = ppo.ppo_loss(params, batch, config)
    # A = [1, 2, -1, -2]: mean 0, ddof=1 std sqrt(10/3) = 1.8257419 -> [.5477226, 1.0954451, -.5477226, -1.0954451]
    # min(A r, A clip(r, .8, 1.2)):  .5477226 | min(1.6431677, 1.3145341) | min(-.3834058, -.4381780) | -1.2049896
    # policy = -mean = -(.5477226 + 1.3145341 - .4381780 - 1.2049896)/4 = -0.0547723
    assert float(aux["policy_loss"]) == pytest.approx(-0.0547723, abs=2e-6)
    # V = [0.5, 1.0, -0.5, 2.5], R = [1, 1, .5, .5]: mean((R-V)^2) = (.25 + 0 + 1 + 4)/4 = 1.3125
    assert float(aux["value_loss"]) == pytest.approx(1.3125, abs=1e-6)
    # entropy of N(., 0.5) = 1/2 + log(2 pi)/2 + log 0.5 = 0.7257913
    assert float(aux["entropy"]) == pytest.approx(0.7257913, abs=1e-6)
    # total = policy - 0.01 * H + 0.5 * value = -0.0547723 - 0.0072579 + 0.65625
    assert float(loss) == pytest.approx(0.5942198, abs=3e-6)
    # approx_kl = mean((r - 1) - log r) = (0 + .0945349 + .0566749 + .0046898)/4
    assert float(aux["approx_kl"]) == pytest.approx(0.0389749, abs=2e-6)
    assert float(aux["clip_fraction"]) == pytest.approx(0.5)  # ratios 1.5 and 0.7


def test_ppo_loss_gradient_by_hand():
    params, batch = hand_batch()
    g = jax.grad(lambda p: ppo.ppo_loss(p, batch, PPOConfig(ent_coef=0.01))[0])(params)
    # critic bias: d/db 0.5 mean((R - V)^2) = mean(V - R) = (-.5 + 0 - 1 + 2)/4 = 0.125
    assert float(g["critic"]["Dense_0"]["bias"][0]) == pytest.approx(0.125, abs=1e-6)
    # actor bias: samples 1 and 2 sit on the clipped branch (zero gradient), sample 0 has z = 0;
    # sample 3: d r / d mean = r z / std = 1.1 * (-2) / 0.5 = -4.4,
    # d policy / d b = -(1/4) A_3 (-4.4) = -(1/4)(-1.0954451)(-4.4) = -1.2049896
    assert float(g["actor"]["Dense_0"]["bias"][0]) == pytest.approx(-1.2049896, abs=1e-5)


def test_ppo_loss_against_numpy_on_random_batch():
    rng = np.random.default_rng(3)
    ka, kc = rng.normal(size=3), rng.normal(size=3)
    params = linear_params(ka, 0.2, kc, -0.1, -0.3)
    n = 16
    obs = rng.normal(size=(n, 3))
    mean = obs @ ka + 0.2
    std = math.exp(-0.3)
    actions = mean + std * rng.normal(size=n) * 1.5
    old = -0.5 * ((actions - mean) / std) ** 2 - math.log(std) - 0.5 * LOG_2PI + rng.normal(size=n) * 0.3
    adv, ret = rng.normal(size=n) * 3 + 1, rng.normal(size=n)
    batch = Batch(
        obs=jnp.asarray(obs, jnp.float32),
        actions=jnp.asarray(actions[:, None], jnp.float32),
        old_log_probs=jnp.asarray(old, jnp.float32),
        advantages=jnp.asarray(adv, jnp.float32),
        returns=jnp.asarray(ret, jnp.float32),
    )
    config = PPOConfig(ent_coef=0.02, vf_coef=0.7, clip_range=0.1)
    loss, aux = ppo.ppo_loss(params, batch, config)
    # numpy, float64
    logp = -0.5 * ((actions - mean) / std) ** 2 - math.log(std) - 0.5 * LOG_2PI
    r = np.exp(logp - old)
    a = (adv - adv.mean()) / (adv.std(ddof=1) + 1e-8)
    pol = -np.mean(np.minimum(a * r, a * np.clip(r, 0.9, 1.1)))
    val = np.mean((ret - (obs @ kc - 0.1)) ** 2)
    ent = 0.5 + 0.5 * LOG_2PI + math.log(std)
    assert float(aux["policy_loss"]) == pytest.approx(pol, rel=1e-4, abs=1e-6)
    assert float(aux["value_loss"]) == pytest.approx(val, rel=1e-5)
    assert float(loss) == pytest.approx(pol - 0.02 * ent + 0.7 * val, rel=1e-4, abs=1e-6)


def adam_mu(opt_state):
    return optax.tree_utils.tree_get(opt_state, "mu")


def test_optimizer_clips_by_one_global_norm():
    config = PPOConfig()  # max_grad_norm 0.5, lr 3e-4, eps 1e-5
    opt = ppo.make_optimizer(config)
    params = {"a": jnp.zeros(2), "b": jnp.zeros(1)}
    grads = {"a": jnp.array([1.2, 0.0]), "b": jnp.array([1.6])}  # global norm sqrt(1.44 + 2.56) = 2
    updates, state = opt.update(grads, opt.init(params), params)
    # global clip: scaled by 0.5 / 2 = 0.25 -> [0.3, 0], [0.4]; Adam's first moment = (1 - 0.9) g
    mu = adam_mu(state)
    np.testing.assert_allclose(np.asarray(mu["a"]), [0.03, 0.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(mu["b"]), [0.04], rtol=1e-6)
    # (an element-wise clip at 0.5 would have given [0.5, 0], [0.5] -> mu 0.05, 0.05)
    assert abs(float(mu["a"][0]) - 0.05) > 0.01 and abs(float(mu["b"][0]) - 0.05) > 0.005
    # first Adam step: -lr * g / (|g| + eps) after bias correction
    np.testing.assert_allclose(np.asarray(updates["a"]), [-3e-4 * 0.3 / (0.3 + 1e-5), 0.0], rtol=1e-5)
    # small gradients pass unclipped, and eps = 1e-5 shows on a gradient of 1e-5:
    # -lr * 1e-5 / (1e-5 + 1e-5) = -lr / 2
    small = {"a": jnp.array([1e-5, 0.1]), "b": jnp.array([0.0])}
    updates, state = opt.update(small, opt.init(params), params)
    np.testing.assert_allclose(np.asarray(adam_mu(state)["a"]), [1e-6, 0.01], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(updates["a"]), [-1.5e-4, -3e-4 * 0.1 / (0.1 + 1e-5)], rtol=1e-4)


# --------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sb3_params():
    """Default-size policy (64, 64), initialised once (jit: the init is an unrolled loop)."""
    return jax.jit(networks.init_policy, static_argnums=1)(jax.random.PRNGKey(0), (64, 64))


def test_init_statistics(sb3_params):
    params = sb3_params
    gains = {"actor": [math.sqrt(2), math.sqrt(2), 0.01], "critic": [math.sqrt(2), math.sqrt(2), 1.0]}
    shapes = [(3, 64), (64, 64), (64, 1)]
    for net, gs in gains.items():
        for i, (gain, shape) in enumerate(zip(gs, shapes)):
            layer = params[net][f"Dense_{i}"]
            k = np.asarray(layer["kernel"], np.float64)
            assert k.shape == shape
            if shape[0] >= shape[1]:  # tall (or square): orthonormal columns, K^T K = gain^2 I
                np.testing.assert_allclose(k.T @ k, gain**2 * np.eye(shape[1]), atol=1e-5 * max(gain**2, 1e-2))
            if shape[0] <= shape[1]:  # wide (or square): orthonormal rows, K K^T = gain^2 I
                np.testing.assert_allclose(k @ k.T, gain**2 * np.eye(shape[0]), atol=1e-5 * max(gain**2, 1e-2))
            assert np.all(np.asarray(layer["bias"]) == 0.0)
    np.testing.assert_array_equal(np.asarray(params["log_std"]), [0.0])
    d = networks.gaussian(params, jnp.zeros((1,)))
    assert float(d.scale[0]) == 1.0  # std 1 in action units
    assert not np.allclose(params["actor"]["Dense_0"]["kernel"], params["critic"]["Dense_0"]["kernel"])
    p5 = networks.init_policy(jax.random.PRNGKey(0), (2,), log_std_init=5.0)
    assert float(p5["log_std"][0]) == 5.0


@pytest.mark.parametrize("shape", [(64, 8), (3, 16)])
def test_orthogonal_is_q_of_gaussian_qr(shape):
    # The docstring's claim: Q of the QR of the Gaussian draw (tall orientation), diag(R) > 0,
    # transposed for a wide kernel. Reference: numpy's Householder QR with the signs fixed.
    key = jax.random.PRNGKey(5)
    m, n = max(shape), min(shape)
    a = np.asarray(jax.random.normal(key, (m, n), jnp.float32), np.float64)
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diag(r))
    q = q if shape[0] >= shape[1] else q.T
    got = np.asarray(networks.orthogonal(2.0)(key, shape), np.float64)
    np.testing.assert_allclose(got, 2.0 * q, atol=2e-5)


@pytest.mark.parametrize("x_shape", [(5, 3), (2, 4, 3), (3,)])
def test_dense_value_and_gradient_match_numpy(x_shape):
    """networks.dense (custom VJP) against the hand-written gradient of x @ W + b in numpy,
    also under vmap (the run axis) and for leading sample axes."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=x_shape).astype(np.float32)
    w = rng.normal(size=(3, 4)).astype(np.float32)
    b = rng.normal(size=(4,)).astype(np.float32)
    c = rng.normal(size=x_shape[:-1] + (4,)).astype(np.float32)  # loss = sum(c * tanh(y))

    def loss(x, w, b):
        return jnp.sum(c * jnp.tanh(networks.dense(x, w, b)))

    y = x @ w + b
    g = c * (1.0 - np.tanh(y) ** 2)  # dloss/dy
    g2, x2 = g.reshape(-1, 4), x.reshape(-1, 3)
    want = (g @ w.T, x2.T @ g2, g2.sum(0))
    np.testing.assert_allclose(np.asarray(networks.dense(x, w, b)), y, rtol=1e-5, atol=1e-5)
    for got, ref in zip(jax.grad(loss, argnums=(0, 1, 2))(x, w, b), want):
        np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-5, atol=1e-5)
    # vmapped over a run axis of two: each run's gradient is its own
    xs, ws, bs = np.stack([x, 2 * x]), np.stack([w, -w]), np.stack([b, b])
    gw = jax.vmap(jax.grad(loss, argnums=1))(xs, ws, bs)
    for i in range(2):
        yi = xs[i] @ ws[i] + bs[i]
        gi = (c * (1.0 - np.tanh(yi) ** 2)).reshape(-1, 4)
        np.testing.assert_allclose(np.asarray(gw[i]), xs[i].reshape(-1, 3).T @ gi, rtol=1e-5, atol=1e-5)


def test_dense_stack_equals_mlp_apply(sb3_params):
    # nonzero biases so that their placement matters
    params = jax.tree.map(lambda x: x + 0.1 * jax.random.normal(jax.random.PRNGKey(3), x.shape), sb3_params)
    x = jax.random.normal(jax.random.PRNGKey(4), (7, 3))
    a_ref = MLP((64, 64), 1, 0.01).apply({"params": params["actor"]}, x)
    v_ref = MLP((64, 64), 1, 1.0).apply({"params": params["critic"]}, x)
    np.testing.assert_allclose(np.asarray(networks.action_mean(params, x)), np.asarray(a_ref), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(networks.value(params, x)), np.asarray(v_ref)[:, 0], rtol=1e-5, atol=1e-6)
    # and MLP.init builds the same parameter tree as init_policy
    tree = jax.eval_shape(lambda: MLP((64, 64), 1, 0.01).init(jax.random.PRNGKey(0), jnp.zeros(3))["params"])
    assert jax.tree.structure(tree) == jax.tree.structure(sb3_params["actor"])
    # log_prob: the Gaussian density summed over the action dim
    a = jnp.array([[0.3], [-2.0], [1.0], [0.0], [5.0], [-1.0], [0.5]])
    lp = networks.log_prob(params, a_ref, a)
    std = float(jnp.exp(params["log_std"][0]))
    ref = -0.5 * ((np.asarray(a) - np.asarray(a_ref)) / std) ** 2 - math.log(std) - 0.5 * LOG_2PI
    np.testing.assert_allclose(np.asarray(lp), ref[:, 0], rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------------------
# Rollout collection
# --------------------------------------------------------------------------------------

ROLL_CFG = PPOConfig(n_steps=64, batch_size=16, n_epochs=2, total_timesteps=128, hidden=(8, 8))
collect = jax.jit(ppo.collect_rollout)


@jax.jit
def replay(env_params, state, actions):
    """Step a deterministic environment with given actions (noise irrelevant there)."""
    noise = jnp.zeros((env.NOISE_DIM,))

    def body(s, a):
        obs, s2, r, te, tr, info = env.step_with_noise(noise, s, a, env_params)
        return s2, (obs, r, te, tr, info["final_observation"])

    return jax.lax.scan(body, state, actions)[1]


def critic_value(params, obs):
    return np.asarray(MLP(ROLL_CFG.hidden, 1, 1.0).apply({"params": params["critic"]}, obs))[..., 0]


def rollout_from(env_params, params, seed=0):
    obs, s = env.reset(jax.random.PRNGKey(seed), env_params)
    ro, s_after, last_obs, last_value = collect(ROLL_CFG, params, env_params, s, obs, jax.random.PRNGKey(seed + 1))
    return obs, s, ro, last_obs, last_value


def test_rollout_stores_unclipped_action():
    p = env.make_params("baseline")  # a Box of +-24 V
    params = networks.init_policy(jax.random.PRNGKey(0), ROLL_CFG.hidden, log_std_init=5.0)  # std 148 V
    obs0, s0, ro, last_obs, last_value = rollout_from(p, params)
    actions, volts = np.asarray(ro.actions)[:, 0], np.asarray(ro.voltage)
    assert np.max(np.abs(actions)) > 24.0  # the buffer holds the raw sample
    assert np.max(np.abs(volts)) <= 24.0
    np.testing.assert_allclose(volts, np.clip(actions, -24, 24), rtol=1e-6)
    # log-probs of the unclipped actions under the collecting policy (numpy Gaussian)
    mean = np.asarray(MLP(ROLL_CFG.hidden, 1, 0.01).apply({"params": params["actor"]}, ro.obs))[:, 0]
    std = math.exp(5.0)
    ref = -0.5 * ((actions - mean) / std) ** 2 - math.log(std) - 0.5 * LOG_2PI
    np.testing.assert_allclose(np.asarray(ro.log_probs), ref, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(ro.values), critic_value(params, ro.obs), rtol=1e-5, atol=1e-6)
    # the stored observations are the ones the actions were taken in
    obs_next, r, te, tr, _ = replay(p, s0, ro.actions[:, 0])
    np.testing.assert_allclose(np.asarray(ro.obs[0]), np.asarray(obs0))
    np.testing.assert_allclose(np.asarray(ro.obs[1:]), np.asarray(obs_next[:-1]), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(last_obs), np.asarray(obs_next[-1]), rtol=1e-5, atol=1e-7)
    assert float(last_value) == pytest.approx(float(critic_value(params, last_obs)), rel=1e-5, abs=1e-6)
    np.testing.assert_allclose(np.asarray(ro.rewards), np.asarray(r), rtol=1e-5)  # no timeout here


def with_biases(params, actor_bias, critic_bias, log_std):
    params = jax.tree.map(lambda x: x, params)
    last = f"Dense_{len(ROLL_CFG.hidden)}"
    params["actor"][last]["bias"] = jnp.array([actor_bias], jnp.float32)
    params["critic"][last]["bias"] = jnp.array([critic_bias], jnp.float32)
    params["log_std"] = jnp.array([log_std], jnp.float32)
    return params


def test_timeouts_bootstrapped():
    p = env.make_params("baseline", episode_steps=10)
    # critic offset 50 so that gamma * V(final obs) ~ 49.5 stands out; small exploration noise
    params = with_biases(networks.init_policy(jax.random.PRNGKey(1), ROLL_CFG.hidden), 3.0, 50.0, -1.0)
    obs0, s0, ro, *_ = rollout_from(p, params)
    _, r, te, tr, final_obs = replay(p, s0, ro.actions[:, 0])
    tr = np.asarray(tr)
    np.testing.assert_array_equal(np.flatnonzero(tr), np.arange(9, 64, 10))
    assert not np.asarray(te).any()
    expected = np.asarray(r, np.float64) + GAMMA * critic_value(params, final_obs) * tr
    np.testing.assert_allclose(np.asarray(ro.rewards), expected, rtol=1e-5, atol=1e-5)
    assert np.all(np.asarray(ro.rewards)[tr] - np.asarray(r)[tr] > 40.0)
    np.testing.assert_array_equal(np.asarray(ro.dones), tr)


def test_terminations_not_bootstrapped():
    p = env.make_params("baseline", end_stop=math.inf)
    # actor head bias 1000 -> clipped to 24 V: the beam passes pi/2 every ~1.5 s
    params = with_biases(networks.init_policy(jax.random.PRNGKey(2), ROLL_CFG.hidden), 1000.0, 50.0, -20.0)
    obs0, s0, ro, *_ = rollout_from(p, params)
    _, r, te, tr, final_obs = replay(p, s0, ro.actions[:, 0])
    te = np.asarray(te)
    assert te.sum() >= 2 and not np.asarray(tr).any()
    np.testing.assert_allclose(np.asarray(ro.rewards), np.asarray(r), rtol=1e-5)  # no gamma V added
    np.testing.assert_array_equal(np.asarray(ro.dones), te)
    # the terminating reward is the scaled one (~ -|theta - r| * remaining steps)
    assert np.all(np.asarray(ro.rewards)[te] < -100.0)


# --------------------------------------------------------------------------------------
# Training: schedule, independence of runs, divergence flag
# --------------------------------------------------------------------------------------

TRAIN_CFG = PPOConfig(n_steps=64, batch_size=16, n_epochs=2, total_timesteps=512, eval_freq=100, hidden=(8, 8))
N_IT = TRAIN_CFG.n_iterations  # 8
TRACED = [
    "learning_rate",
    "gamma",
    "gae_lambda",
    "clip_range",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
    "adam_eps",
    "log_std_init",
]


@pytest.fixture(scope="module")
def train_env():
    return env.make_params("new_setting", substeps=1)  # one RK4 sub-step: cheaper to compile


@pytest.fixture(scope="module")
def alone(train_env):
    """One run trained alone, iteration by iteration (keeping the state before each)."""
    state = jax.jit(ppo.init_train_state)(TRAIN_CFG, train_env, jax.random.PRNGKey(0))
    step = jax.jit(ppo.run_iterations, static_argnums=4)
    states, metrics = [state], []
    for i in range(N_IT):
        state, m = step(TRAIN_CFG, train_env, state, jnp.int32(i), 1)
        states.append(state)
        metrics.append(m)
    metrics = jax.tree.map(lambda *x: jnp.concatenate(x), *metrics)
    return states, metrics


@pytest.fixture(scope="module")
def batched(train_env):
    """Three runs vmapped over (config, key): two normal, one with a huge learning rate."""
    axes = TRAIN_CFG.replace(**{name: None for name in TRACED})
    axes = axes.replace(learning_rate=0)
    configs = TRAIN_CFG.replace(learning_rate=jnp.array([3e-4, 3e-4, 1e30], jnp.float32))
    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
    return jax.jit(jax.vmap(ppo.train, in_axes=(axes, None, 0)))(configs, train_env, keys)


def test_eval_schedule(alone, train_env):
    states, m = alone
    # SB3: the EvalCallback fires after env step k when k % eval_freq == 0, inside the rollout
    # that contains step k; rollout i holds steps i*64+1 .. (i+1)*64.
    expected = []
    for i in range(N_IT):
        ks = [k for k in range(i * 64 + 1, (i + 1) * 64 + 1) if k % 100 == 0]
        expected.append(ks[0] if ks else -1)
    assert expected == [-1, 100, -1, 200, 300, -1, 400, 500]
    np.testing.assert_array_equal(np.asarray(m.eval_step), expected)
    has = np.asarray(m.eval_step) >= 0
    assert np.all(np.isfinite(np.asarray(m.eval_deviation)[has]))
    assert np.all(np.isnan(np.asarray(m.eval_deviation)[~has]))
    # the policy evaluated is the one collecting that rollout: the parameters before update i
    for i in np.flatnonzero(has)[:2]:
        ev = ppo.evaluate_policy(states[i].params, train_env)
        assert float(m.eval_deviation[i]) == pytest.approx(float(ev.deviation_deg), rel=1e-5)
        assert float(m.eval_voltage[i]) == pytest.approx(float(ev.voltage), rel=1e-5)


def test_eval_callback_step_on_host_ints_is_the_compiled_schedule(alone):
    """The hardware loop calls ppo.eval_callback_step with Python ints: the same schedule."""
    _, m = alone
    host = []
    for i in range(N_IT):
        steps_after, eval_step, has_eval = ppo.eval_callback_step(TRAIN_CFG, i)
        assert steps_after == (i + 1) * 64 and isinstance(has_eval, bool)
        host.append(eval_step if has_eval else -1)
    np.testing.assert_array_equal(np.asarray(m.eval_step), host)


def test_finish_rollout_is_collect_rollouts_post_processing():
    """What the hardware update builds from host arrays (finish_rollout with the means
    recomputed) is collect_rollout's Rollout and last value."""
    p = env.make_params("baseline", episode_steps=10)
    params = with_biases(networks.init_policy(jax.random.PRNGKey(1), ROLL_CFG.hidden), 3.0, 50.0, -1.0)
    obs0, s0, ro, last_obs, last_value = rollout_from(p, params)
    _, r, te, tr, final_obs = replay(p, s0, ro.actions[:, 0])
    voltage = ro.voltage
    got, got_last = ppo.finish_rollout(
        ROLL_CFG,
        params,
        ro.obs,
        ro.actions,
        networks.action_mean(params, ro.obs),
        r,
        te,
        tr,
        final_obs,
        voltage,
        last_obs,
    )
    for name in ("obs", "actions", "log_probs", "values", "rewards", "dones", "voltage"):
        np.testing.assert_allclose(
            np.asarray(getattr(got, name)), np.asarray(getattr(ro, name)), rtol=1e-5, atol=1e-5, err_msg=name
        )
    np.testing.assert_allclose(float(got_last), float(last_value), rtol=1e-6)


def test_all_finite():
    params = {"w": jnp.ones(3)}
    assert bool(ppo.all_finite(params, {"loss": jnp.float32(1.0)}))
    assert not bool(ppo.all_finite(params, {"loss": jnp.float32(jnp.nan)}))
    assert not bool(ppo.all_finite({"w": jnp.array([1.0, jnp.inf])}, {"loss": jnp.float32(1.0)}))


def test_runs_are_independent(alone, batched):
    states, m_alone = alone
    final, m_b = batched
    for f in dataclasses.fields(m_alone):
        a = np.asarray(getattr(m_alone, f.name))
        b = np.asarray(getattr(m_b, f.name))[0]
        if a.dtype.kind in "bi":
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6, equal_nan=True, err_msg=f.name)
    for x, y in zip(jax.tree.leaves(states[-1].params), jax.tree.leaves(jax.tree.map(lambda v: v[0], final.params))):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
    # the second normal run had another seed: it is not a copy
    assert not np.allclose(np.asarray(m_b.value_loss[0]), np.asarray(m_b.value_loss[1]))


def test_divergence_flag(batched):
    final, m = batched
    diverged = np.asarray(final.diverged_at)
    # learning rate 1e30: the first update already produces non-finite losses -> step 64
    assert diverged[2] == 64 and not bool(m.finite[2, 0])
    # the normal runs beside it stay finite and unflagged
    np.testing.assert_array_equal(diverged[:2], [-1, -1])
    assert np.all(np.asarray(m.finite)[:2])
    for leaf in jax.tree.leaves(jax.tree.map(lambda v: v[:2], final.params)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    for name in ("policy_loss", "value_loss", "entropy", "approx_kl", "rollout_reward"):
        assert np.all(np.isfinite(np.asarray(getattr(m, name))[:2])), name


def test_steps_to_threshold():
    step = np.array([[-1, 100, -1, 200, 300], [-1, 100, -1, 200, 300]])
    dev = np.array([[np.nan, 5.0, np.nan, 3.9, 2.0], [np.nan, 5.0, np.nan, 4.5, 4.1]])
    np.testing.assert_array_equal(ppo.steps_to_threshold(step, dev), [200, -1])
    np.testing.assert_array_equal(np.asarray(ppo.steps_to_threshold(jnp.asarray(step), jnp.asarray(dev))), [200, -1])
    assert int(ppo.steps_to_threshold(step[0], dev[0], threshold_deg=5.0)) == 100
