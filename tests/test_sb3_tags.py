"""SB3's ``rollout/ep_rew_mean``, ``rollout/ep_len_mean``, ``train/loss``,
``train/explained_variance`` and ``train/std`` (issue 35 item 1), each against an independent
computation: the episode window against gymnasium's ``RecordEpisodeStatistics`` (a deque of the
last 100 episodes, as SB3's Monitor and ``ep_info_buffer``) over a step-by-step replay of the same
episodes through the gymnasium adapter; the explained variance against SB3's formula in numpy on
the rollout's values and numpy GAE returns; ``train/std`` against ``exp(log_std)`` of the
parameters; ``train/loss`` against ``pg + ent_coef * ent + vf_coef * vf``. Then the study's
TensorBoard files read back, and a resume from a checkpoint of the layout before these fields.

Tiny shapes (64-step rollouts, 5-step episodes, 8-unit layers): seconds.
"""

from __future__ import annotations

import csv
import math
from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.learner import networks, ppo
from aero_jax.learner.ppo import PPOConfig
from aero_jax.task import env

# One minibatch per epoch and one epoch: the logged loss components are the last minibatch's.
CFG = PPOConfig(n_steps=64, batch_size=64, n_epochs=1, total_timesteps=640, eval_freq=640, hidden=(8, 8), ent_coef=0.01)
N_IT = CFG.n_iterations  # 10 rollouts of 64 steps: 128 episodes of 5 steps, more than the window's 100


def _numpy_explained_variance(y_pred, y_true) -> float:
    """SB3 ``common/utils.py``: ``nan if var(y) == 0 else 1 - var(y - y_pred) / var(y)``."""
    y_pred, y_true = np.asarray(y_pred, np.float64), np.asarray(y_true, np.float64)
    var_y = np.var(y_true)
    return math.nan if var_y == 0 else float(1 - np.var(y_true - y_pred) / var_y)


def _numpy_gae_returns(rewards, values, dones, last_value, gamma, lam) -> np.ndarray:
    """SB3 ``RolloutBuffer.compute_returns_and_advantage``, a loop in float64."""
    T = len(rewards)
    adv, gae = np.zeros(T), 0.0
    for t in reversed(range(T)):
        next_value = last_value if t == T - 1 else values[t + 1]
        nd = 1.0 - float(dones[t])
        delta = rewards[t] + gamma * next_value * nd - values[t]
        gae = delta + gamma * lam * nd * gae
        adv[t] = gae
    return adv + np.asarray(values, np.float64)


# --------------------------------------------------------------------------------------
# The pieces, on hand values
# --------------------------------------------------------------------------------------


def test_explained_variance_is_sb3s_formula():
    # var(y) = 1.25, var(y - y_pred) = var([0, 0, 0, -1]) = 0.1875: 1 - 0.15
    assert float(ppo.explained_variance(jnp.array([1.0, 2.0, 3.0, 5.0]), jnp.array([1.0, 2.0, 3.0, 4.0]))) == (
        pytest.approx(0.85, rel=1e-6)
    )
    assert math.isnan(float(ppo.explained_variance(jnp.array([1.0, 2.0]), jnp.array([3.0, 3.0]))))  # var(y) = 0
    rng = np.random.default_rng(0)
    y, p = rng.normal(size=50).astype(np.float32), rng.normal(size=50).astype(np.float32)
    assert float(ppo.explained_variance(jnp.asarray(p), jnp.asarray(y))) == pytest.approx(
        _numpy_explained_variance(p, y), rel=1e-5
    )


def test_the_episode_window_is_sb3s_ep_info_buffer():
    """Random rewards and episode ends over many rollouts (rollouts without an end, several
    ends in a row, more than 100 episodes): the window's means are those of a deque(maxlen=100)
    fed step by step; an untracked episode in progress (a resumed older checkpoint) is left out."""
    rng = np.random.default_rng(1)
    record = jax.jit(ppo.record_episodes)
    for tracked in (True, False):
        window = ppo.empty_episode_window(tracked=tracked)
        buf, ret, length, skip = deque(maxlen=100), 0.0, 0, not tracked
        for k in range(40):
            r = rng.normal(size=16).astype(np.float32)
            d = rng.random(16) < (0.0 if k % 5 == 1 else 0.4)
            window = record(window, jnp.asarray(r), jnp.asarray(d))
            for x, done in zip(r, d):
                ret, length = ret + float(x), length + 1
                if done:
                    if not skip:
                        buf.append((ret, length))
                    ret, length, skip = 0.0, 0, False
            rew_mean, len_mean = (float(v) for v in ppo.episode_means(window))
            if not buf:
                assert math.isnan(rew_mean) and math.isnan(len_mean)  # SB3 logs nothing yet
                continue
            assert rew_mean == pytest.approx(np.mean([b[0] for b in buf]), rel=1e-5, abs=1e-5)
            assert len_mean == pytest.approx(np.mean([b[1] for b in buf]), rel=1e-6)
        assert int(window.count) > 100 + 50  # the ring wrapped
        assert int(window.current_length) == length and float(window.current_return) == pytest.approx(ret, abs=1e-4)


def test_the_last_minibatch_gives_train_loss():
    """Two epochs of one minibatch: ``train/loss`` is the second epoch's loss (at the
    parameters after the first step), not the mean of the two."""
    config = PPOConfig(n_steps=32, batch_size=32, n_epochs=2, total_timesteps=32, eval_freq=32, hidden=(8, 8))
    rng = np.random.default_rng(2)
    obs, actions = (
        jnp.asarray(rng.normal(size=(32, 3)), jnp.float32),
        jnp.asarray(rng.normal(size=(32, 1)), jnp.float32),
    )
    rewards, dones = jnp.asarray(rng.normal(size=32), jnp.float32), jnp.asarray(rng.random(32) < 0.2)

    @jax.jit
    def update_and_by_hand(key):
        k_params, k_update = jax.random.split(key)
        params = networks.init_policy(k_params, config.hidden)
        rollout, last_value = ppo.finish_rollout(
            config,
            params,
            obs,
            actions,
            networks.action_mean(params, obs),
            rewards,
            dones,
            ~dones,
            obs,
            jnp.zeros(32),
            obs[-1],
        )  # a hand-made rollout: the update's input, not its subject
        opt_state = ppo.make_optimizer(config).init(params)
        new_params, _, _, logged = ppo.ppo_update_logged(config, params, opt_state, rollout, last_value, k_update)
        adv, ret = ppo.compute_gae(rollout.rewards, rollout.values, rollout.dones, last_value, 0.99, 0.95)
        batch = ppo.Batch(rollout.obs, rollout.actions, rollout.log_probs, adv, ret)
        # One minibatch holds the whole rollout: its permutation changes only the order of the sums.
        after_one, _, _ = ppo.minibatch_update(config, params, opt_state, batch)
        return logged, ppo.ppo_loss(params, batch, config)[0], ppo.ppo_loss(after_one, batch, config)[0], new_params

    logged, first_loss, second_loss, new_params = update_and_by_hand(jax.random.PRNGKey(3))
    assert float(logged["loss"]) == pytest.approx(float(second_loss), rel=1e-4, abs=1e-6)
    assert abs(float(second_loss - first_loss)) > 1e-3 * abs(float(first_loss))  # the mean would be told apart
    assert float(logged["std"]) == pytest.approx(float(np.mean(np.exp(np.asarray(new_params["log_std"])))), rel=1e-6)


# --------------------------------------------------------------------------------------
# A tiny training run against a step-by-step gymnasium replay
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_episodes():
    """The Baseline with 5-step episodes, one RK4 sub-step (cheap to compile)."""
    return env.make_params("baseline", substeps=1, episode_steps=5)


@pytest.fixture(scope="module")
def trained(short_episodes):
    """One run trained iteration by iteration (the state before each kept) and its metrics."""
    state = jax.jit(ppo.init_train_state)(CFG, short_episodes, jax.random.PRNGKey(0))
    step = jax.jit(ppo.run_iterations, static_argnums=4)
    states, metrics = [state], []
    for i in range(N_IT):
        state, m = step(CFG, short_episodes, state, jnp.int32(i), 1)
        states.append(state)
        metrics.append(m)
    return states, jax.tree.map(lambda *x: np.concatenate([np.asarray(v) for v in x]), *metrics)


def test_ep_rew_mean_and_ep_len_mean_replay_with_gymnasiums_episode_statistics(trained, short_episodes):
    """The training episodes replayed one step at a time through the gymnasium adapter, fed
    the same uniforms and the same actions (the collecting policy's mean + std x the rollout's
    normal draws), and counted by ``gymnasium.wrappers.RecordEpisodeStatistics`` (its own deque
    of the last 100 returns and lengths, summed in float64)."""
    gymnasium = pytest.importorskip("gymnasium")
    from aero_jax import gym as aero_gym

    states, m = trained
    uniforms: deque = deque()

    class Replay(aero_gym.Aero2PitchEnv):
        def _noise(self):
            return uniforms.popleft()

    stats = gymnasium.wrappers.RecordEpisodeStatistics(Replay(params=short_episodes), buffer_length=100)
    _, k_reset, _ = jax.random.split(jax.random.PRNGKey(0), 3)  # init_train_state's reset
    uniforms.append(np.asarray(env.draw_noise(k_reset, short_episodes)))
    obs, _ = stats.reset()
    mean_fn = jax.jit(networks.action_mean)
    episodes = 0
    for i in range(N_IT):
        params = states[i].params
        _, k_rollout, _ = jax.random.split(states[i].key, 3)  # ppo_iteration's keys
        k_act, k_env = jax.random.split(k_rollout)  # collect_rollout's
        eps = np.asarray(jax.random.normal(k_act, (CFG.n_steps, 1)))
        noise = np.asarray(env.draw_noise(k_env, short_episodes, (CFG.n_steps,)))
        std = np.exp(np.asarray(params["log_std"]))
        for t in range(CFG.n_steps):
            action = np.asarray(mean_fn(params, jnp.asarray(obs))) + std * eps[t]
            uniforms.append(noise[t])
            obs, _, terminated, truncated, _ = stats.step(action)
            if terminated or truncated:  # the JAX env resets from the same step's uniforms
                episodes += 1
                uniforms.append(noise[t])
                obs, _ = stats.reset()
        np.testing.assert_allclose(obs, np.asarray(states[i + 1].obs), rtol=1e-4, atol=1e-6)  # the same episodes
        assert float(m.ep_rew_mean[i]) == pytest.approx(np.mean(stats.return_queue), rel=1e-5)
        assert float(m.ep_len_mean[i]) == pytest.approx(np.mean(stats.length_queue), rel=1e-6)
        assert int(states[i + 1].episodes.count) == episodes
    assert episodes > 100 and len(stats.return_queue) == 100


def test_train_logs_against_the_rollout_and_the_parameters(trained, short_episodes):
    """``train/explained_variance`` against SB3's formula in numpy on the rollout's values and
    numpy GAE returns, ``train/std`` against ``exp(log_std)`` of the parameters after the update,
    ``train/loss`` against ``pg + ent_coef * (-entropy) + vf_coef * vf`` (one minibatch: the
    logged components are its own)."""
    states, m = trained
    collect = jax.jit(ppo.collect_rollout)
    for i in (0, N_IT - 1):
        _, k_rollout, _ = jax.random.split(states[i].key, 3)
        rollout, _, _, last_value = collect(
            CFG, states[i].params, short_episodes, states[i].env_state, states[i].obs, k_rollout
        )
        values = np.asarray(rollout.values, np.float64)
        returns = _numpy_gae_returns(
            np.asarray(rollout.rewards, np.float64), values, np.asarray(rollout.dones), float(last_value), 0.99, 0.95
        )
        assert float(m.explained_variance[i]) == pytest.approx(_numpy_explained_variance(values, returns), abs=2e-5)
        std = float(np.mean(np.exp(np.asarray(states[i + 1].params["log_std"], np.float64))))
        assert float(m.std[i]) == pytest.approx(std, rel=1e-6)
    sb3_loss = m.policy_loss.astype(np.float64) - 0.01 * m.entropy + 0.5 * m.value_loss
    np.testing.assert_allclose(m.loss, sb3_loss, rtol=1e-5, atol=1e-7)
    assert np.all(np.isfinite(m.explained_variance)) and np.all(m.std > 0)


# --------------------------------------------------------------------------------------
# A study: the TensorBoard files, and a resume from a checkpoint of the older layout
# --------------------------------------------------------------------------------------

LOGGED_TAGS = {
    "rollout/ep_rew_mean": "ep_rew_mean",
    "rollout/ep_len_mean": "ep_len_mean",
    "train/loss": "loss",
    "train/explained_variance": "explained_variance",
    "train/std": "std",
}


def _scalars(run_dir) -> dict:
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    acc = ea.EventAccumulator(str(run_dir), size_guidance={ea.SCALARS: 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_a_studys_tensorboard_holds_sb3s_logged_values(tiny_sweep_run):
    """Read back from the event files: every run's five tags at every iteration's step, equal to
    ``metrics.npz`` (float32); ``train/std`` of the last iteration is ``mean(exp(log_std))`` of
    the run's saved final policy; the Baseline's 800-step episodes complete in every rollout
    (``rollout/ep_len_mean`` 800 unless a pitch limit ended one earlier); the New setting's task
    is continuing (no episode ends but at the pitch limit: no event while none has)."""
    from aero_jax.learner.policy_files import load_policy

    out = tiny_sweep_run.out
    with np.load(out / "metrics.npz") as z:
        arms, metrics = [str(a) for a in z["arms"]], {k: z[f"train_{k}"] for k in LOGGED_TAGS.values()}
        seeds = len(z["seeds"])
    for a, arm in enumerate(arms):
        for seed in range(seeds):
            events = _scalars(out / "tb" / arm / f"seed_{seed}")
            for tag, name in LOGGED_TAGS.items():
                want = [(2048 * (i + 1), float(v)) for i, v in enumerate(metrics[name][a, seed]) if np.isfinite(v)]
                assert events.get(tag, []) == want, (arm, seed, tag)
            assert len(events["train/loss"]) == 2 and len(events["train/std"]) == 2
            saved = load_policy(out, arm, seed).params["log_std"]
            assert events["train/std"][-1][1] == pytest.approx(float(np.mean(np.exp(np.asarray(saved)))), rel=1e-6)
            if arm == "a":
                assert [s for s, _ in events["rollout/ep_len_mean"]] == [2048, 4096]
                assert all(0 < v <= 800 for _, v in events["rollout/ep_len_mean"])


def test_a_checkpoint_of_the_older_layout_resumes_with_the_window_empty(
    tmp_path, sweep_toml, tiny_sweep_run, monkeypatch
):
    """A study checkpointed by an aero_jax before these fields (no ``state.episodes``, none of
    ``metrics.`` LOGGED_FIELDS, no ``tree_layout``: rewritten here from today's checkpoint as that
    code wrote it) resumes to every earlier number of the uninterrupted run, bit for bit; the
    iterations trained before have no SB3 logged values (empty CSV cells, no events), the episode
    window starts empty, without the episode then in progress."""
    from aero_jax.store.checkpointer import Checkpointer, orbax_restore
    from aero_jax.sweep import cli, runner

    toml = sweep_toml.write(tmp_path)  # tiny_sweep_run's shapes
    out = tmp_path / "out"
    monkeypatch.setenv(cli.STOP_ENV, "1")
    assert cli.main([str(toml), "--out", str(out)]) == 3
    monkeypatch.delenv(cli.STOP_ENV)
    ck = Checkpointer(out / runner.CHECKPOINT_DIR)
    meta = ck.latest()
    assert meta["tree_layout"] == runner.CHECKPOINT_LAYOUT == 2
    old = orbax_restore(ck.directory / meta["path"])  # the tree as orbax stores it: nested dicts
    del old["state"]["episodes"]
    for name in ppo.LOGGED_FIELDS:
        del old["metrics"][name]
    ck.save(meta["step"], old, {k: v for k, v in meta.items() if k not in ("step", "path", "tree_layout")})
    assert "tree_layout" not in ck.latest()

    assert cli.main([str(toml), "--out", str(out), "--resume"]) == 0
    with np.load(out / "metrics.npz") as got, np.load(tiny_sweep_run.out / "metrics.npz") as want:
        logged = {f"train_{name}" for name in ppo.LOGGED_FIELDS}
        for key in set(want.files) - logged:
            assert np.array_equal(got[key], want[key], equal_nan=got[key].dtype.kind == "f"), key
        for key in logged:
            assert np.isnan(got[key][:, :, 0]).all(), key  # trained before the fields existed
        for key in ("train_loss", "train_explained_variance", "train_std"):
            assert np.isfinite(got[key][:, :, 1]).all(), key
        assert np.isfinite(got["train_ep_rew_mean"][0, :, 1]).all()  # arm a, the Baseline: 800-step episodes
        for key in ("train_loss", "train_explained_variance", "train_std"):  # not of the window
            assert np.array_equal(got[key][:, :, 1], want[key][:, :, 1]), key
    events = _scalars(out / "tb" / "a" / "seed_1")
    assert [s for s, _ in events["rollout/ep_rew_mean"]] == [4096]  # none while the window was empty
    assert [s for s, _ in events["train/value_loss"]] == [2048, 4096]
    rows = [r for r in csv.DictReader(open(out / "progress.csv")) if r["arm"] == "a" and r["seed"] == "1"]
    assert rows[0]["rollout/ep_rew_mean"] == "" and rows[1]["rollout/ep_rew_mean"] != ""
