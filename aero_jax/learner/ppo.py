"""PPO as Stable-Baselines3 runs it at its defaults, as pure functions of named pytrees.

Every behaviour of SB3's PPO maps to one function here (``docs/ppo-semantics.md`` lists them,
with the tests that check them). ``train(config, env_params, key)`` is one pure function, so

    jax.jit(jax.vmap(jax.vmap(train, (None, None, 0)), (None, 0, None)))(config, arms, seeds)

trains every arm x seed at once. Runs never mix: there is no reduction over the run axis.

Shapes below are per run; ``T = n_steps`` (2048), ``B = batch_size`` (64).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from aero_jax.config import ConfigError, check_value, is_number, knob
from aero_jax.learner import networks, permutation
from aero_jax.task import env as env_lib
from aero_jax.task import evaluation
from aero_jax.task.env import EnvParams, EnvState

_POS = dict(lo=0.0, lo_closed=False, hi_closed=False)  # (0, inf)
_COUNT = dict(lo=1, integer=True)  # a positive integer


@struct.dataclass
class PPOConfig:
    """SB3 PPO hyperparameters (``stable_baselines3/ppo/ppo.py`` defaults, version 2.x), each
    with its valid range. Static fields set shapes and loop lengths (a change recompiles);
    the others are traced data, so a sweep may give each arm its own (``TRACED_FIELDS``)."""

    n_steps: int = knob(2048, **_COUNT, static=True)
    """Rollout length per update [steps]."""
    batch_size: int = knob(64, 2, integer=True, static=True)
    """Minibatch size (>= 2: advantages are normalised with ddof=1)."""
    n_epochs: int = knob(10, **_COUNT, static=True)
    """Passes over the rollout per update."""
    hidden: tuple = dataclasses.field(default=(64, 64), metadata={"pytree_node": False})
    """Widths of the actor's and the critic's tanh hidden layers (separate networks)."""
    total_timesteps: int = knob(1_000_000, **_COUNT, static=True)
    """Steps per run, rounded up to whole rollouts as SB3 does."""
    eval_freq: int = knob(10_000, **_COUNT, static=True)
    """EvalCallback: evaluate every this many env steps."""
    minibatch_unroll: int = knob(1, 1, 64, integer=True, static=True)
    """Minibatch steps per iteration of the compiled minibatch loop (``lax.scan(unroll=)``). A
    performance knob, not SB3 semantics: the same steps in the same order, but XLA fuses
    across unrolled steps, so numbers differ at float-reassociation level. 1 by default:
    unrolling made the study's program slower on the CPU (``results/reference/bench/README.md``)."""

    precision: str = dataclasses.field(default="f32", metadata={"pytree_node": False})
    """Matmul precision of the hidden-to-hidden layers (``networks.PRECISIONS``): ``"f32"``
    (default, SB3's numbers) or ``"bf16"`` (bf16 operands, f32 accumulation; parameters,
    gradients and Adam state stay f32; the evaluations run in f32). Meant for accelerators: on
    the CPU it learns the same and is no faster (``results/reference/bench/README.md``)."""

    learning_rate: float = knob(3e-4, **_POS)
    gamma: float = knob(0.99, 0.0, 1.0)
    gae_lambda: float = knob(0.95, 0.0, 1.0)
    clip_range: float = knob(0.2, **_POS)
    ent_coef: float = knob(0.0, 0.0, hi_closed=False)
    vf_coef: float = knob(0.5, 0.0, hi_closed=False)
    max_grad_norm: float = knob(0.5, **_POS)
    adam_eps: float = knob(1e-5, **_POS)
    log_std_init: float = knob(0.0, -20.0, 20.0)
    """Initial log std of the Gaussian policy, in action units (0: std 1 V unnormalised, 1/24
    of the range normalised; ln 24 makes the unnormalised Box explore as the normalised one)."""

    @property
    def n_iterations(self) -> int:
        """Rollouts SB3 collects: its learn loop runs while num_timesteps < total_timesteps,
        so the total is rounded up to whole rollouts (1M -> 489 rollouts, 1,001,472 steps)."""
        return math.ceil(self.total_timesteps / self.n_steps)

    @property
    def steps_per_run(self) -> int:
        return self.n_iterations * self.n_steps

    @property
    def n_minibatches(self) -> int:
        return self.n_steps // self.batch_size

    @classmethod
    def from_defaults(cls, where: str = "PPOConfig", **overrides) -> "PPOConfig":
        """SB3's defaults with overrides, each checked against its declared range; unknown
        names and inconsistent combinations raise ``ConfigError``."""
        values: dict[str, Any] = {}
        for name, value in overrides.items():
            if name not in FIELDS:
                raise ConfigError(f"{where}: unknown PPO field {name!r}; valid fields: {', '.join(sorted(FIELDS))}")
            if name == "hidden":
                values[name] = _check_hidden(value, where)
            elif name == "precision":
                if value not in networks.PRECISIONS:
                    raise ConfigError(
                        f"{where}: precision = {value!r}; valid choices: {', '.join(networks.PRECISIONS)}"
                    )
                values[name] = value
            else:
                values[name] = check_value(cls, name, value, where)
        config = cls(**values)
        config.validate(where)
        return config

    def validate(self, where: str = "PPOConfig") -> None:
        """The checks that involve several fields."""
        if self.n_steps % self.batch_size:
            raise ConfigError(
                f"{where}: n_steps ({self.n_steps}) must be a multiple of batch_size "
                f"({self.batch_size}) (SB3 would use a short last minibatch)"
            )
        if self.eval_freq < self.n_steps:
            raise ConfigError(
                f"{where}: eval_freq ({self.eval_freq}) must be >= n_steps ({self.n_steps}): "
                f"the compiled loop records at most one evaluation per rollout"
            )
        if self.eval_freq > self.steps_per_run:
            raise ConfigError(
                f"{where}: eval_freq ({self.eval_freq}) must be <= the steps per run "
                f"({self.steps_per_run:,}), or no evaluation would run"
            )


def _check_hidden(value, where: str) -> tuple:
    ok = (
        isinstance(value, (list, tuple))
        and len(value) > 0
        and all(is_number(w) and float(w) == int(w) and w >= 1 for w in value)
    )
    if not ok:
        raise ConfigError(
            f"{where}: hidden = {value!r} must be a non-empty list of positive integer widths, e.g. [64, 64]"
        )
    return tuple(int(w) for w in value)


FIELDS = {f.name for f in dataclasses.fields(PPOConfig)}
TRACED_FIELDS = tuple(f.name for f in dataclasses.fields(PPOConfig) if f.metadata.get("pytree_node", True))
"""Fields that are data in the compiled program: a sweep arm may set its own."""
STATIC_FIELDS = tuple(sorted(FIELDS - set(TRACED_FIELDS)))
"""Fields that set shapes or loop lengths: the same for every run of one program."""


# --------------------------------------------------------------------------------------
# Pytrees
# --------------------------------------------------------------------------------------


@struct.dataclass
class Rollout:
    """One rollout of ``T`` steps, as SB3's RolloutBuffer holds it after collection."""

    obs: jax.Array  # [T, 3] observation the action was taken in
    actions: jax.Array  # [T, 1] the UNCLIPPED sampled action
    log_probs: jax.Array  # [T] log pi(action) under the collecting policy
    values: jax.Array  # [T] V(obs)
    rewards: jax.Array  # [T] reward, + gamma V(final obs) on a timeout
    dones: jax.Array  # [T] episode ended (terminated or truncated) at this step
    voltage: jax.Array  # [T] applied voltage [V] (for logging)
    env_rewards: jax.Array  # [T] the reward the environment returned (Monitor's; no bootstrap), for logging


@struct.dataclass
class Batch:
    """What one gradient step sees: ``[N, ...]`` samples of a rollout."""

    obs: jax.Array  # [N, 3]
    actions: jax.Array  # [N, 1]
    old_log_probs: jax.Array  # [N]
    advantages: jax.Array  # [N] (not yet normalised)
    returns: jax.Array  # [N]


EPISODE_WINDOW = 100
"""Completed episodes SB3's ``rollout/ep_rew_mean`` and ``ep_len_mean`` average over (its
``ep_info_buffer``: ``deque(maxlen=stats_window_size)``, 100 by default)."""


@struct.dataclass
class EpisodeWindow:
    """SB3's ``ep_info_buffer`` as a ring: the return and length of the last :data:`EPISODE_WINDOW`
    completed training episodes of one run, and the episode in progress.

    An episode is completed when it terminates or is truncated (Monitor records both); its return
    is the sum of the rewards the environment returned (Monitor's, without the timeout bootstrap).
    Logging only: nothing of it enters the PPO computation.
    """

    returns: jax.Array  # [EPISODE_WINDOW] float32 episode returns, ring slot count % EPISODE_WINDOW next
    lengths: jax.Array  # [EPISODE_WINDOW] int32 episode lengths [steps]
    count: jax.Array  # int32 completed episodes recorded so far (the ring holds min(count, 100))
    current_return: jax.Array  # float32 return so far of the episode in progress
    current_length: jax.Array  # int32 its steps so far
    tracked: jax.Array  # bool: current_* cover the episode in progress from its start


def empty_episode_window(tracked: bool = True) -> EpisodeWindow:
    """No episode completed yet. ``tracked=False``: the episode in progress began before the
    window existed (a resumed checkpoint of an aero_jax without it), so it is left out when it ends."""
    return EpisodeWindow(
        returns=jnp.zeros((EPISODE_WINDOW,), jnp.float32),
        lengths=jnp.zeros((EPISODE_WINDOW,), jnp.int32),
        count=jnp.zeros((), jnp.int32),
        current_return=jnp.zeros((), jnp.float32),
        current_length=jnp.zeros((), jnp.int32),
        tracked=jnp.array(tracked),
    )


@struct.dataclass
class TrainState:
    """Everything a run carries from one PPO iteration to the next."""

    params: Any  # networks.init_policy
    opt_state: Any
    env_state: EnvState
    obs: jax.Array  # [3] the observation the next rollout starts from
    key: jax.Array
    diverged_at: jax.Array  # int32 env step at which loss or params turned non-finite, -1 if never
    episodes: EpisodeWindow
    """The completed episodes SB3's ``rollout/ep_*_mean`` average (logging only; a checkpoint of an
    aero_jax without it resumes with it empty: :func:`empty_episode_window`)."""


@struct.dataclass
class IterationMetrics:
    """Per PPO iteration (stacked along a leading axis by the scan)."""

    eval_step: jax.Array  # int32 env step of the evaluation in this rollout, -1 if none
    eval_deviation: jax.Array  # [deg] NaN if none
    eval_voltage: jax.Array  # [V] NaN if none
    eval_crashed: jax.Array  # bool
    policy_loss: jax.Array
    value_loss: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array
    clip_fraction: jax.Array
    rollout_reward: jax.Array  # mean reward per step of the rollout
    rollout_voltage: jax.Array  # mean |V| of the rollout [V]
    episodes: jax.Array  # episodes that ended in the rollout
    finite: jax.Array  # bool: losses and parameters finite after the update
    # SB3's logger values (``stable_baselines3/common/on_policy_algorithm.py``, ``ppo/ppo.py``):
    ep_rew_mean: jax.Array  # rollout/ep_rew_mean: mean return of the last 100 completed episodes, NaN if none
    ep_len_mean: jax.Array  # rollout/ep_len_mean: their mean length [steps], NaN if none
    loss: jax.Array  # train/loss: the total loss of the last minibatch of the last epoch
    explained_variance: jax.Array  # train/explained_variance of the rollout's values for its GAE returns
    std: jax.Array  # train/std: mean exp(log_std) after the update [action units]


LOGGED_FIELDS = ("ep_rew_mean", "ep_len_mean", "loss", "explained_variance", "std")
"""The :class:`IterationMetrics` fields of SB3's ``rollout/ep_*_mean`` and ``train/{loss,
explained_variance, std}``: a study checkpointed by an aero_jax before them lacks them."""


# --------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------


def make_optimizer(config: PPOConfig) -> optax.GradientTransformation:
    """SB3: one Adam over all parameters (eps 1e-5, torch betas) after ONE global-norm clip."""
    return optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm),
        optax.adam(config.learning_rate, b1=0.9, b2=0.999, eps=config.adam_eps),
    )


def init_train_state(config: PPOConfig, env_params: EnvParams, key: jax.Array) -> TrainState:
    """Fresh policy (SB3 init), optimizer state and a reset environment."""
    k_params, k_reset, k_run = jax.random.split(key, 3)
    params = networks.init_policy(k_params, config.hidden, log_std_init=config.log_std_init)
    obs, env_state = env_lib.reset(k_reset, env_params)
    return TrainState(
        params=params,
        opt_state=make_optimizer(config).init(params),
        env_state=env_state,
        obs=obs,
        key=k_run,
        diverged_at=jnp.array(-1, jnp.int32),
        episodes=empty_episode_window(),
    )


def collect_rollout(
    config: PPOConfig, params, env_params: EnvParams, env_state: EnvState, obs: jax.Array, key: jax.Array
):
    """SB3 ``collect_rollouts`` for one env: ``(Rollout, env_state, last_obs, last_value)``.

    The sampled action is clipped to the Box by the environment; the unclipped one is stored.
    All of the rollout's randomness is drawn up front, and the values and log-probs of the
    whole rollout are computed after the loop in one batched pass with the same parameters:
    the loop body is only the actor's mean, the sample and the plant.
    """
    T = config.n_steps
    k_act, k_env = jax.random.split(key)
    eps = jax.random.normal(k_act, (T, 1))
    env_noise = env_lib.draw_noise(k_env, env_params, (T,))
    std = jnp.exp(params["log_std"])

    def one_step(carry, xs):
        env_state, obs = carry
        eps_t, noise_t = xs
        mean = networks.action_mean(params, obs, config.precision)
        action = mean + std * eps_t
        next_obs, env_state, reward, terminated, truncated, info = env_lib.step_with_noise(
            noise_t, env_state, action[0], env_params
        )
        out = (obs, action, mean, reward, terminated, truncated, info["final_observation"], info["voltage"])
        return (env_state, next_obs), out

    (env_state, last_obs), (obs_buf, actions, means, rewards, terminated, truncated, final_obs, voltage) = jax.lax.scan(
        one_step, (env_state, obs), (eps, env_noise)
    )
    rollout, last_value = finish_rollout(
        config, params, obs_buf, actions, means, rewards, terminated, truncated, final_obs, voltage, last_obs
    )
    return rollout, env_state, last_obs, last_value


def finish_rollout(
    config: PPOConfig, params, obs, actions, means, rewards, terminated, truncated, final_obs, voltage, last_obs
):
    """SB3's post-processing of collected transitions: ``(Rollout, last_value)``.

    ``obs, final_obs: [T, 3]``, ``actions, means: [T, 1]`` (the unclipped sample and the
    actor's mean it was drawn around), ``rewards, voltage: [T]``, ``terminated, truncated: [T]``
    bool, ``last_obs: [3]``. Values and log-probs under the collecting ``params``, and the
    timeout bootstrap. Used by :func:`collect_rollout` and by the hardware loop's host rollouts.
    """
    values = networks.value(params, obs, config.precision)
    env_rewards = rewards
    # SB3 on_policy_algorithm.py: "Handle timeout by bootstrapping with value function"
    # (issue #633): only truncations, never terminations, get gamma * V(terminal_observation).
    final_values = networks.value(params, final_obs, config.precision)
    rewards = rewards + config.gamma * final_values * truncated
    rollout = Rollout(
        obs=obs,
        actions=actions,
        log_probs=networks.log_prob(params, means, actions),
        values=values,
        rewards=rewards,
        dones=terminated | truncated,
        voltage=voltage,
        env_rewards=env_rewards,
    )
    return rollout, networks.value(params, last_obs, config.precision)


def compute_gae(rewards, values, dones, last_value, gamma, gae_lambda):
    """SB3 ``RolloutBuffer.compute_returns_and_advantage``.

    ``rewards, values, dones: [T]``; ``last_value: []`` is V of the observation after the
    rollout. delta_t = r_t + gamma V_{t+1} (1 - done_t) - V_t and
    A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}; returns = A + V.
    Returns ``(advantages [T], returns [T])``.
    """
    chex.assert_rank([rewards, values, dones, last_value], [1, 1, 1, 0])
    next_values = jnp.concatenate([values[1:], last_value[None]])
    not_done = 1.0 - dones.astype(values.dtype)
    deltas = rewards + gamma * next_values * not_done - values

    def backward(gae, xs):
        delta, nd = xs
        gae = delta + gamma * gae_lambda * nd * gae
        return gae, gae

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(last_value), (deltas, not_done), reverse=True)
    return advantages, advantages + values


def normalize_advantages(advantages):
    """Per-minibatch (A - mean) / (std + 1e-8) with torch's unbiased std (ddof=1)."""
    return (advantages - advantages.mean()) / (jnp.std(advantages, ddof=1) + 1e-8)


def ppo_loss(params, batch: Batch, config: PPOConfig):
    """SB3 PPO.train's loss on one minibatch: ``(loss, aux)``.

    policy = -mean(min(A r, A clip(r, 1-eps, 1+eps))), value = mean((R - V)^2) (no 1/2, no
    clipping), total = policy - ent_coef mean(H) + vf_coef value.
    """
    mean = networks.action_mean(params, batch.obs, config.precision)
    log_prob = networks.log_prob(params, mean, batch.actions)
    entropy = networks.entropy(params, mean)
    values = networks.value(params, batch.obs, config.precision)
    advantages = normalize_advantages(batch.advantages)

    log_ratio = log_prob - batch.old_log_probs
    ratio = jnp.exp(log_ratio)
    clipped = jnp.clip(ratio, 1.0 - config.clip_range, 1.0 + config.clip_range)
    policy_loss = -jnp.mean(jnp.minimum(advantages * ratio, advantages * clipped))
    value_loss = jnp.mean((batch.returns - values) ** 2)
    entropy_loss = -jnp.mean(entropy)
    loss = policy_loss + config.ent_coef * entropy_loss + config.vf_coef * value_loss
    aux = {
        "policy_loss": policy_loss,
        "value_loss": value_loss,
        "entropy": -entropy_loss,
        "approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
        "clip_fraction": jnp.mean((jnp.abs(ratio - 1.0) > config.clip_range).astype(jnp.float32)),
    }
    return loss, aux


def minibatch_update(config: PPOConfig, params, opt_state, batch: Batch):
    """One gradient step: grad of :func:`ppo_loss`, global-norm clip, Adam. ``aux`` holds the
    loss components and the total ``"loss"`` (before the step)."""
    (loss, aux), grads = jax.value_and_grad(ppo_loss, has_aux=True)(params, batch, config)
    updates, opt_state = make_optimizer(config).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, {**aux, "loss": loss}


def update_epoch(config: PPOConfig, params, opt_state, data: Batch, key):
    """One pass over the rollout: a fresh permutation, consecutive minibatches of ``B``."""
    # permutation.permutation: the same kind of uniform permutation as jax.random.permutation,
    # with sorts that XLA CPU runs about 5x faster (see its module docstring).
    perm = permutation.permutation(key, config.n_steps).reshape(config.n_minibatches, config.batch_size)

    def one_minibatch(carry, idx):
        params, opt_state = carry
        batch = jax.tree.map(lambda x: x[idx], data)
        params, opt_state, aux = minibatch_update(config, params, opt_state, batch)
        return (params, opt_state), aux

    (params, opt_state), aux = jax.lax.scan(one_minibatch, (params, opt_state), perm, unroll=config.minibatch_unroll)
    return params, opt_state, aux


def explained_variance(y_pred, y_true):
    """SB3 ``common/utils.py`` ``explained_variance``: ``1 - Var[y_true - y_pred] / Var[y_true]``
    (population variances), NaN when ``Var[y_true] == 0``. ``[N]`` arrays; a scalar."""
    var_y = jnp.var(y_true)
    return jnp.where(var_y == 0, jnp.nan, 1.0 - jnp.var(y_true - y_pred) / jnp.where(var_y == 0, 1.0, var_y))


def ppo_update(config: PPOConfig, params, opt_state, rollout: Rollout, last_value, key):
    """SB3 ``PPO.train`` after a rollout: GAE, then ``n_epochs`` epochs of minibatch steps.

    ``rollout`` may come from :func:`collect_rollout` or from the host (the hardware loop).
    Returns ``(params, opt_state, aux)`` with ``aux`` the losses averaged over all steps.
    """
    params, opt_state, aux, _ = ppo_update_logged(config, params, opt_state, rollout, last_value, key)
    return params, opt_state, aux


def ppo_update_logged(config: PPOConfig, params, opt_state, rollout: Rollout, last_value, key):
    """:func:`ppo_update` with the rest of what SB3's ``PPO.train`` logs: ``(params, opt_state,
    aux, logged)``, ``logged`` = ``{"loss"``: the total loss of the last minibatch of the last
    epoch (SB3's ``loss.item()``), ``"explained_variance"``: of the rollout's values for its GAE
    returns (:func:`explained_variance`), ``"std"``: ``mean(exp(log_std))`` after the update``}``.
    The update is :func:`ppo_update`'s, the same numbers."""
    advantages, returns = compute_gae(
        rollout.rewards, rollout.values, rollout.dones, last_value, config.gamma, config.gae_lambda
    )
    data = Batch(
        obs=rollout.obs,
        actions=rollout.actions,
        old_log_probs=rollout.log_probs,
        advantages=advantages,
        returns=returns,
    )

    def one_epoch(carry, k):
        params, opt_state = carry
        params, opt_state, aux = update_epoch(config, params, opt_state, data, k)
        return (params, opt_state), aux

    (params, opt_state), aux = jax.lax.scan(one_epoch, (params, opt_state), jax.random.split(key, config.n_epochs))
    losses = aux.pop("loss")  # [n_epochs, n_minibatches]
    logged = {
        "loss": losses[-1, -1],
        "explained_variance": explained_variance(rollout.values, returns),
        "std": jnp.mean(jnp.exp(params["log_std"])),
    }
    return params, opt_state, jax.tree.map(jnp.mean, aux), logged


def deterministic_policy(params):
    """SB3 ``deterministic=True``: the Gaussian mean (the environment clips it to the Box)."""
    return lambda obs: networks.action_mean(params, obs)[0]


def evaluate_policy(params, env_params: EnvParams) -> evaluation.EvalMetrics:
    """The EvalCallback's run of the current policy on the 80 s profile."""
    return evaluation.evaluate(deterministic_policy(params), env_params)[0]


def _nan_eval():
    nan = jnp.array(jnp.nan, jnp.float32)
    return evaluation.EvalMetrics(deviation_deg=nan, voltage=nan, crashed=jnp.array(False))


def eval_callback_step(config: PPOConfig, iteration):
    """EvalCallback's timing for rollout ``iteration`` (0-based): ``(steps_after, eval_step, has_eval)``.

    EvalCallback fires when num_timesteps % eval_freq == 0, inside collect_rollouts: the policy
    evaluated at step k is the one collecting the rollout that contains step k. ``eval_step``
    is the evaluation's env step if ``has_eval``; ``steps_after`` the env steps after the
    rollout. Works on Python ints (the hardware loop) and traced int32 (the compiled loop).
    """
    steps_before = iteration * config.n_steps
    steps_after = steps_before + config.n_steps
    eval_step = (steps_after // config.eval_freq) * config.eval_freq
    return steps_after, eval_step, eval_step > steps_before


def rollout_stats(rollout: Rollout) -> dict:
    """The logged summary of a rollout: mean reward per step, mean |V| [V], episodes ended."""
    return {
        "rollout_reward": jnp.mean(rollout.rewards),
        "rollout_voltage": jnp.mean(jnp.abs(rollout.voltage)),
        "episodes": jnp.sum(rollout.dones).astype(jnp.int32),
    }


def record_episodes(window: EpisodeWindow, env_rewards, dones) -> EpisodeWindow:
    """``window`` after a rollout's ``env_rewards [T]`` and ``dones [T]`` (bool): SB3's Monitor
    and ``_update_info_buffer``, vectorised. The returns within each episode are a segmented
    associative scan (the carried return of the episode in progress as its first element),
    the lengths steps since the episode's start; the episodes completed in the rollout go into the
    ring in order (only the last :data:`EPISODE_WINDOW` of them, so every slot is written once)."""
    W, T = EPISODE_WINDOW, dones.shape[0]
    t = jnp.arange(T, dtype=jnp.int32)
    starts = jnp.concatenate([jnp.zeros((1,), bool), dones[:-1]])  # an episode starts after each end

    def segmented_sum(a, b):
        (va, sa), (vb, sb) = a, b
        return jnp.where(sb, vb, va + vb), sa | sb

    values = jnp.concatenate([window.current_return[None], env_rewards.astype(jnp.float32)])
    running, _ = jax.lax.associative_scan(segmented_sum, (values, jnp.concatenate([jnp.ones((1,), bool), starts])))
    running = running[1:]  # [T] return of the episode in progress, through step t
    last_start = jax.lax.cummax(jnp.where(starts, t, -1))
    length = jnp.where(last_start >= 0, t - last_start + 1, window.current_length + t + 1)

    nth = jnp.cumsum(dones.astype(jnp.int32)) - 1  # which of the rollout's completed episodes ends at t
    recorded = dones & (window.tracked | (nth > 0))
    ordinal = window.count + jnp.cumsum(recorded.astype(jnp.int32)) - 1
    count = window.count + jnp.sum(recorded.astype(jnp.int32))
    slot = jnp.where(recorded & (ordinal >= count - W), ordinal % W, W)  # W: dropped
    ended = dones[-1]
    return EpisodeWindow(
        returns=window.returns.at[slot].set(running, mode="drop"),
        lengths=window.lengths.at[slot].set(length, mode="drop"),
        count=count,
        current_return=jnp.where(ended, 0.0, running[-1]).astype(jnp.float32),
        current_length=jnp.where(ended, 0, length[-1]).astype(jnp.int32),
        tracked=window.tracked | jnp.any(dones),
    )


def episode_means(window: EpisodeWindow):
    """SB3's ``rollout/ep_rew_mean`` and ``rollout/ep_len_mean``: ``safe_mean`` of the window's
    returns and lengths, ``(NaN, NaN)`` while no episode has completed."""
    n = jnp.minimum(window.count, EPISODE_WINDOW)
    held = jnp.arange(EPISODE_WINDOW) < n
    denominator = jnp.maximum(n, 1).astype(jnp.float32)
    rew = jnp.sum(jnp.where(held, window.returns, 0.0)) / denominator
    length = jnp.sum(jnp.where(held, window.lengths, 0)).astype(jnp.float32) / denominator
    return jnp.where(n > 0, rew, jnp.nan), jnp.where(n > 0, length, jnp.nan)


def all_finite(params, aux):
    """Whether every parameter and every loss of an update is finite (a bool scalar)."""
    leaves = jax.tree.leaves(params) + list(aux.values())
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def ppo_iteration(config: PPOConfig, env_params: EnvParams, state: TrainState, iteration):
    """Collect one rollout, evaluate if an EvalCallback step falls in it, update.

    ``iteration`` must not be batched across runs (it is the scan index), so the evaluation is
    a real ``lax.cond`` and costs nothing in the iterations without one.
    """
    key, k_rollout, k_epochs = jax.random.split(state.key, 3)
    steps_after, eval_step, has_eval = eval_callback_step(config, iteration)
    ev = jax.lax.cond(has_eval, lambda: evaluate_policy(state.params, env_params), _nan_eval)

    rollout, env_state, last_obs, last_value = collect_rollout(
        config, state.params, env_params, state.env_state, state.obs, k_rollout
    )
    params, opt_state, aux, logged = ppo_update_logged(
        config, state.params, state.opt_state, rollout, last_value, k_epochs
    )
    episodes = record_episodes(state.episodes, rollout.env_rewards, rollout.dones)
    ep_rew_mean, ep_len_mean = episode_means(episodes)

    finite = all_finite(params, aux)
    diverged_at = jnp.where((state.diverged_at < 0) & ~finite, steps_after, state.diverged_at)

    new_state = TrainState(
        params=params,
        opt_state=opt_state,
        env_state=env_state,
        obs=last_obs,
        key=key,
        diverged_at=diverged_at.astype(jnp.int32),
        episodes=episodes,
    )
    metrics = IterationMetrics(
        eval_step=jnp.where(has_eval, eval_step, -1).astype(jnp.int32),
        eval_deviation=ev.deviation_deg,
        eval_voltage=ev.voltage,
        eval_crashed=ev.crashed,
        policy_loss=aux["policy_loss"],
        value_loss=aux["value_loss"],
        entropy=aux["entropy"],
        approx_kl=aux["approx_kl"],
        clip_fraction=aux["clip_fraction"],
        **rollout_stats(rollout),
        finite=finite,
        ep_rew_mean=ep_rew_mean,
        ep_len_mean=ep_len_mean,
        **logged,
    )
    return new_state, metrics


def run_iterations(config: PPOConfig, env_params: EnvParams, state: TrainState, first_iteration, n_iterations: int):
    """``n_iterations`` (static) PPO iterations from ``first_iteration`` (unbatched)."""

    def body(state, iteration):
        return ppo_iteration(config, env_params, state, iteration)

    iterations = first_iteration + jnp.arange(n_iterations, dtype=jnp.int32)
    return jax.lax.scan(body, state, iterations)


def train(config: PPOConfig, env_params: EnvParams, key: jax.Array):
    """A whole SB3 ``PPO.learn(total_timesteps)``: ``(final TrainState, IterationMetrics [n_it])``."""
    state = init_train_state(config, env_params, key)
    return run_iterations(config, env_params, state, jnp.int32(0), config.n_iterations)


def steps_to_threshold(eval_step, eval_deviation, threshold_deg=evaluation.THRESHOLD_DEG):
    """First evaluation step at or under ``threshold_deg`` mean deviation, -1 if never.

    Works on host arrays ``[..., n_iterations]`` (numpy or jax)."""
    xp = jnp if isinstance(eval_deviation, jax.Array) else __import__("numpy")
    hit = (eval_step >= 0) & (eval_deviation <= threshold_deg)
    big = xp.iinfo(xp.int32).max
    first = xp.min(xp.where(hit, eval_step, big), axis=-1)
    return xp.where(first == big, -1, first)
