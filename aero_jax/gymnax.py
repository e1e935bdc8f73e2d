"""A gymnax ``Environment`` over the functional environment: :class:`Aero2Pitch`.

For gymnax-based trainers (rejax, PureJaxRL and their kin)::

    from aero_jax import gymnax as aero_gymnax
    env, params = aero_gymnax.make("new_setting", action_penalty=0.25)
    obs, state = env.reset(key, params)
    obs, state, reward, done, info = env.step(key, state, action, params)   # gymnax < 1.0

    from rejax import PPO
    algo = PPO.create(env=env, env_params=params, num_envs=10, num_steps=2048)

The keyword arguments are those of :func:`aero_jax.env.make_params` (a preset name and field
overrides, ``NAME_deg`` for angles). The gymnax params pytree *is* aero_jax's
:class:`~aero_jax.env.EnvParams`, so formulations stack (:func:`aero_jax.env.stack`) and vmap
as data through one compiled step, as they do in aero_jax's own trainer.

This is not a second implementation: :meth:`Aero2Pitch.step` draws ``env.noise_dim(params)`` uniforms from
its key and calls :func:`aero_jax.env.step_with_noise`, exactly as :func:`aero_jax.env.step`
does, so on the same key it returns the same observation, state, reward, termination and
truncation (the plant, formulation, target signal and horizon are aero_jax's). gymnax's own
``Environment.step`` splits the key into a step key and a reset key; it is overridden so that
one key means one trajectory in both APIs (and one uniform draw per step instead of two).

Two gymnax APIs exist, and the installed one decides what ``step`` returns
(:data:`STEP_RETURNS_TRUNCATED`):

* gymnax < 1.0 (what rejax 0.1.x and PureJaxRL unpack): ``obs, state, reward, done, info``
  with ``done = terminated | truncated``.
* gymnax >= 1.0: ``obs, state, reward, terminated, truncated, info``.

Either way ``info`` holds ``terminated`` and ``truncated`` (bool), ``final_observation`` [3]
(the observation before the automatic reset), ``voltage`` applied [V], ``theta`` reached
[rad], ``deviation`` |theta - r| [rad] and ``penalty`` (the std of the normalised voltage over
the penalty window).

Timeouts: gymnax trainers (rejax's PPO, PureJaxRL) treat ``done`` as terminal in GAE, so at a
truncation they bootstrap with 0, not with the value of ``info["final_observation"]`` as SB3
does (SB3 adds gamma * V(terminal_observation) to the reward of a timeout). On the Baseline's
800-step episodes this biases the value target of the last steps of every episode; on the New
setting's 1,000,000-step horizon it practically never happens. Results of a gymnax trainer
are therefore not an SB3 replication; aero_jax's own PPO (:mod:`aero_jax.learner.ppo`) is.

rejax as its documentation shows works unchanged, its default evaluation included::

    import jax
    from rejax import PPO
    from aero_jax import gymnax as aero_gymnax

    env, params = aero_gymnax.make("new_setting")
    algo = PPO.create(env=env, env_params=params, total_timesteps=1_000_000, num_envs=1,
                      num_steps=2048, num_epochs=10, num_minibatches=32, eval_freq=20_480)
    train_state, (lengths, returns) = jax.jit(algo.train)(jax.random.PRNGKey(0))

:func:`make` and :attr:`Aero2Pitch.default_params` return :class:`Aero2PitchParams`, aero_jax's
``EnvParams`` with gymnax's ``max_steps_in_episode``, which rejax's default evaluation reads as
the length of an evaluation episode: ``min(episode_steps, 800)``, the horizon capped at the
paper's 80 s evaluation (the New setting's 1,000,000-step horizon would run each of rejax's 128
evaluation episodes for 100,000 s). The fields are ``EnvParams``' and nothing else, so every
aero_jax function takes them; plain ``EnvParams`` (from :func:`aero_jax.env.make_params`) work
in every method too, and :meth:`Aero2PitchParams.of` converts one (rejax's default evaluation
needs it; ``jax.tree.map`` does not stack the two types together). rejax evaluates on the
training environment (random targets for the New setting), not on the paper's profile
(:mod:`aero_jax.task.evaluation`). For another evaluation length or number of episodes use
:func:`rejax_eval_callback` (``algo.replace(eval_callback=...)``).

Spaces: observation ``Box((3,), float32)`` = (theta, theta - theta_prev, r), bounded as in
:func:`aero_jax.gym.observation_bounds`; action ``Box((1,), float32)`` of +-1 when
``normalize_action`` else +-``max_voltage`` volts (the formulation's ``action_bound``). The
bounds are Python floats for concrete params (rejax stores them in a hashed flax module) and
traced arrays inside ``jit``.

Without gymnax installed the class still works (same ``step``/``reset``, the gymnax >= 1.0
return convention, a minimal :class:`Box`), it just is not a gymnax ``Environment``.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from aero_jax.task import env as env_lib
from aero_jax.task import formulation as fm
from aero_jax.task.env import EnvParams, EnvState
from aero_jax.task.evaluation import EVAL_STEPS

try:  # absolute import: this module's own name does not shadow the gymnax package
    from gymnax.environments import environment as _gx_env
    from gymnax.environments import spaces as _gx_spaces

    HAVE_GYMNAX = True
    _Base = _gx_env.Environment
    Box = _gx_spaces.Box
except ImportError:  # the optional extra is not installed
    HAVE_GYMNAX = False
    _Base = object

    class Box:
        """The subset of ``gymnax.environments.spaces.Box`` used here: ``low``, ``high``,
        ``shape``, ``dtype``, ``sample``, ``contains``."""

        def __init__(self, low, high, shape, dtype=jnp.float32):
            self.low, self.high, self.shape, self.dtype = low, high, shape, dtype

        def sample(self, key: jax.Array) -> jax.Array:
            return jax.random.uniform(key, self.shape, minval=self.low, maxval=self.high).astype(self.dtype)

        def contains(self, x: jax.Array) -> jax.Array:
            return jnp.logical_and(jnp.all(x >= self.low), jnp.all(x <= self.high))


__all__ = [
    "Aero2Pitch",
    "Aero2PitchParams",
    "make",
    "observation_high",
    "rejax_eval_callback",
    "Box",
    "HAVE_GYMNAX",
    "STEP_RETURNS_TRUNCATED",
    "ENV_NAME",
]

ENV_NAME = "Aero2Pitch-v0"

# gymnax 1.0 added ``is_truncated`` together with the six-element step; older versions (the
# ones rejax and PureJaxRL unpack) return five elements with done = terminated | truncated.
STEP_RETURNS_TRUNCATED: bool = (not HAVE_GYMNAX) or hasattr(_Base, "is_truncated")
"""True: ``step`` returns ``(obs, state, reward, terminated, truncated, info)``; False:
``(obs, state, reward, done, info)``."""


def _concrete_or_traced(x):
    """A Python float where ``x`` is concrete (hashable space bounds), else ``x`` itself."""
    try:
        return float(x)
    except (TypeError, jax.errors.ConcretizationTypeError):  # a tracer inside jit
        return x


def _scalar_action(action) -> jax.Array:
    """gymnax trainers pass actions of shape (1,); aero_jax's step takes shape ()."""
    return jnp.reshape(jnp.asarray(action, jnp.float32), ())


def observation_high(params: EnvParams) -> jax.Array:
    """Half-widths ``[3]`` (float32) of the observation Box, in observation units.

    The same bounds as :func:`aero_jax.gym.observation_bounds` (whose reasons apply), written
    with ``jax.numpy`` so that they also trace: |theta| <= end_stop, |omega| <= 2 end_stop,
    |r| <= max(target_range, max |profile|), divided by the normalisation scales, with a
    relative margin of 1e-5 for float32 rounding (infinite without an end stop).
    """
    f, p = params.formulation, params.plant
    angle = jnp.where(f.normalize_observation, f.pitch_scale, 1.0)
    omega = jnp.where(f.normalize_observation, f.velocity_scale, 1.0)
    stop = jnp.asarray(p.end_stop, jnp.float32)
    r_max = jnp.maximum(f.target_range, jnp.max(jnp.abs(jnp.asarray(f.profile))))
    high = jnp.stack([stop / angle, 2.0 * stop / omega, r_max / angle])
    return (high * (1.0 + 1e-5)).astype(jnp.float32)


@struct.dataclass
class Aero2PitchParams(EnvParams):
    """aero_jax's :class:`~aero_jax.env.EnvParams` (the same fields, nothing added) with
    gymnax's ``max_steps_in_episode``, which rejax's default evaluation reads."""

    @property
    def max_steps_in_episode(self):
        """Length of one evaluation episode [steps]: ``min(episode_steps, 800)``, the horizon
        capped at the paper's 80 s evaluation. A Python int for concrete params, an array for
        traced or stacked ones (rejax reads it inside its jitted ``train``)."""
        steps = self.formulation.episode_steps
        if isinstance(steps, int):
            return min(steps, EVAL_STEPS)
        return jnp.minimum(steps, EVAL_STEPS)

    @classmethod
    def of(cls, params: EnvParams) -> "Aero2PitchParams":
        """``params`` (an ``EnvParams``) as :class:`Aero2PitchParams`: the same leaves."""
        return cls(formulation=params.formulation, plant=params.plant, randomization=params.randomization)


class Aero2Pitch(_Base):
    """The Aero 2 pitch task as a gymnax environment; params are :class:`EnvParams`
    (:class:`Aero2PitchParams` from :func:`make` and :attr:`default_params`).

    Args:
        preset: a preset of ``configs/presets.toml`` (``"baseline"``, ``"new_setting"``, ...),
            giving :attr:`default_params`.
        **overrides: field overrides for :func:`aero_jax.env.make_params`.

    Every method takes the params explicitly, so one instance serves every formulation
    (``default_params`` only fills in ``params=None``). ``state`` is aero_jax's
    :class:`EnvState`; its ``time`` counts steps since the last reset, as gymnax's does.
    """

    def __init__(self, preset: str = "baseline", **overrides: Any):
        super().__init__()
        self.preset = preset
        self._default_params = Aero2PitchParams.of(
            env_lib.make_params(preset, where=f"aero_jax.gymnax.{ENV_NAME}", **overrides)
        )

    # ---- gymnax's properties -------------------------------------------------------------

    @property
    def default_params(self) -> Aero2PitchParams:
        """The preset's :class:`EnvParams` with the constructor's overrides, as
        :class:`Aero2PitchParams` (with gymnax's ``max_steps_in_episode``)."""
        return self._default_params

    @property
    def name(self) -> str:
        return ENV_NAME

    @property
    def num_actions(self) -> int:
        """Dimension of the continuous action (the voltage): 1."""
        return 1

    # ---- reset and step ------------------------------------------------------------------

    @partial(jax.jit, static_argnames=("self",))
    def step(self, key: jax.Array, state: EnvState, action, params: EnvParams | None = None):
        """One 0.1 s step with automatic reset: :func:`aero_jax.env.step` on the same key.

        Args:
            key: PRNG key; ``env.noise_dim(params)`` uniforms are drawn from it (target redraw, new target,
                reset pitch, reset target), as in :func:`aero_jax.env.step`.
            state: :class:`EnvState`.
            action: shape ``(1,)`` (gymnax trainers) or ``()``, in the formulation's action
                units (volts, or [-1, 1] when normalised); clipped to the Box.
            params: :class:`EnvParams` (``default_params`` when None).

        Returns:
            ``(obs [3], state, reward, done, info)`` under gymnax < 1.0, else
            ``(obs [3], state, reward, terminated, truncated, info)``; at ``done`` the obs and
            state are already those of the next episode (module docstring for ``info``).
        """
        params = self.default_params if params is None else params
        noise = env_lib.draw_noise(key, params)
        obs, state, reward, terminated, truncated, info = env_lib.step_with_noise(
            noise, state, _scalar_action(action), params
        )
        info = {**info, "terminated": terminated, "truncated": truncated}
        if STEP_RETURNS_TRUNCATED:
            return obs, state, reward, terminated, truncated, info
        return obs, state, reward, terminated | truncated, info

    @partial(jax.jit, static_argnames=("self",))
    def reset(self, key: jax.Array, params: EnvParams | None = None):
        """``(obs [3], state)`` of a new episode: :func:`aero_jax.env.reset` on the same key."""
        return self.reset_env(key, self.default_params if params is None else params)

    def step_env(self, key: jax.Array, state: EnvState, action, params: EnvParams):
        """gymnax's transition without reset: :func:`aero_jax.env.step_no_reset` on the
        uniforms of ``key``.

        Returns ``(obs [3], state, reward, done, info)`` under gymnax < 1.0 (done =
        terminated | truncated, which gymnax's own ``step`` would reset on), else
        ``(obs, state, reward, terminated, info)`` (gymnax >= 1.0 takes truncation from
        :meth:`is_truncated`).
        """
        noise = env_lib.draw_noise(key, params)
        obs, state, reward, terminated, truncated, info = env_lib.step_no_reset(
            noise, state, _scalar_action(action), params
        )
        info = {**info, "terminated": terminated, "truncated": truncated}
        return obs, state, reward, (terminated if STEP_RETURNS_TRUNCATED else terminated | truncated), info

    def reset_env(self, key: jax.Array, params: EnvParams):
        """``(obs [3], state)``: :func:`aero_jax.env.reset`."""
        return env_lib.reset(key, params)

    def is_truncated(self, state: EnvState, params: EnvParams) -> jax.Array:
        """gymnax >= 1.0's time limit: the formulation's horizon ``episode_steps``. (gymnax lets
        it coincide with a termination; aero_jax's own ``truncated``, which :meth:`step`
        returns, excludes that case.)"""
        return state.time >= params.formulation.episode_steps

    def get_obs(self, state: EnvState, params: EnvParams | None = None, key=None) -> jax.Array:
        """The observation ``[3]`` of ``state``, as ``step`` and ``reset`` return it."""
        f = (self.default_params if params is None else params).formulation
        return fm.observe(f, state.plant.theta, state.prev_theta, state.target)

    # ---- spaces --------------------------------------------------------------------------

    def action_space(self, params: EnvParams | None = None) -> Box:
        """``Box(-bound, bound, (1,))``: bound 1 when ``normalize_action``, else max_voltage [V]."""
        f = (self.default_params if params is None else params).formulation
        bound = _concrete_or_traced(fm.action_bound(f, jnp))
        return Box(low=-bound, high=bound, shape=(1,), dtype=jnp.float32)

    def observation_space(self, params: EnvParams | None = None) -> Box:
        """``Box((3,), float32)`` of (theta, theta - theta_prev, r); see :func:`observation_high`."""
        high = observation_high(self.default_params if params is None else params)
        return Box(low=-high, high=high, shape=(3,), dtype=jnp.float32)


def make(preset: str = "baseline", **overrides: Any) -> tuple[Aero2Pitch, Aero2PitchParams]:
    """``(env, env.default_params)``, like ``gymnax.make``: the keyword arguments are those of
    :func:`aero_jax.env.make_params`; the params are :class:`Aero2PitchParams`."""
    env = Aero2Pitch(preset, **overrides)
    return env, env.default_params


def rejax_eval_callback(num_seeds: int = 128, max_steps: int | None = None):
    """rejax's default evaluation callback with the number of episodes and their length chosen.

    rejax's own (128 episodes of ``env_params.max_steps_in_episode`` steps) works on
    :class:`Aero2PitchParams`; this one also takes plain ``EnvParams``. Use as
    ``algo = algo.replace(eval_callback=rejax_eval_callback(...))``. An episode is evaluated
    for at most ``max_steps`` steps (default ``episode_steps``; give a smaller number for the
    New setting's 1,000,000-step horizon). Returns ``(lengths, returns)`` ``[num_seeds]`` like
    rejax's.
    """
    from rejax.evaluate import evaluate  # the optional extra

    def callback(algo, ts, rng):
        # Traced inside rejax's jitted train; evaluate's while_loop takes a traced bound.
        steps = algo.env_params.formulation.episode_steps if max_steps is None else max_steps
        return evaluate(algo.make_act(ts), rng, algo.env, algo.env_params, num_seeds, steps)

    return callback
