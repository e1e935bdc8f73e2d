"""A ``gymnasium.Env`` over the functional environment: ``aero_jax/Aero2Pitch-v0``.

For users of gymnasium-based tooling (Stable-Baselines3, CleanRL, rllib)::

    import gymnasium
    import aero_jax.gym  # registers the id
    env = gymnasium.make("aero_jax/Aero2Pitch-v0", preset="new_setting", normalize_action=False)

or, without the import, ``gymnasium.make("aero_jax.gym:aero_jax/Aero2Pitch-v0", ...)``.

The keyword arguments are those of :func:`aero_jax.env.make_params` (a preset name and field
overrides, ``NAME_deg`` for angles), or ``params=`` an :class:`~aero_jax.env.EnvParams`.

This is not a second implementation: every step is one call of a jitted function around
:func:`aero_jax.env.step_with_noise` (the same plant, formulation, reward, termination and
truncation), and every reset one of :func:`aero_jax.env.reset_with_noise`. Their uniforms
(``NOISE_DIM`` per call) are drawn from the env's own ``np_random``, so ``reset(seed=...)``
makes an episode reproducible as gymnasium requires.

Differences from the JAX env, both required by the gymnasium API:

* The JAX env resets itself when an episode ends; this one does not. At
  ``terminated or truncated`` it returns the observation before the reset (the JAX env's
  ``info["final_observation"]``) and keeps the state before the reset, and the caller resets
  (SB3's DummyVecEnv does, and stores that observation as ``terminal_observation`` for the
  timeout bootstrap).
* The horizon is the formulation's ``episode_steps``, applied by the JAX env itself, so the id
  is registered without gymnasium's TimeLimit wrapper (``max_episode_steps=None``); a
  TimeLimit on top would cut episodes at its own horizon, not the formulation's.

Spaces: observation ``Box((3,), float32)`` = (theta, theta - theta_prev, r), in rad, rad per
step and rad, or divided by (pitch_scale, velocity_scale, pitch_scale) when normalised;
action ``Box((1,), float32)`` of +-1 when ``normalize_action`` else +-max_voltage volts.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces

from aero_jax.task import env as env_lib
from aero_jax.task import formulation as fm
from aero_jax.task.env import EnvParams, EnvState

ENV_ID = "aero_jax/Aero2Pitch-v0"

_INFO_KEYS = ("voltage", "theta", "target", "deviation", "penalty")


def _packed_step(noise, state, action, params):
    """:func:`aero_jax.env.step_no_reset` (gymnasium resets on the caller's request, not by
    itself) with its host-bound outputs packed into one float32 vector
    ``[obs (3), reward, terminated, truncated, *_INFO_KEYS]``: one device-to-host transfer per
    step instead of eleven (each costs a sync)."""
    obs, next_state, reward, terminated, truncated, info = env_lib.step_no_reset(noise, state, action, params)
    # The target paired with this step's reward is the one shown when acting (env.py).
    info = {**info, "target": state.target}
    scalars = [reward, terminated, truncated] + [info[k] for k in _INFO_KEYS]
    packed = jnp.concatenate([obs, jnp.stack([jnp.asarray(x, jnp.float32) for x in scalars])])
    return next_state, packed


# Params are traced arguments, so one compilation per process serves every preset.
_jit_step = jax.jit(_packed_step)
_jit_reset = jax.jit(env_lib.reset_with_noise)


def observation_bounds(params: EnvParams) -> np.ndarray:
    """Half-widths ``[3]`` of the observation Box (float32), in observation units.

    With a finite end stop the pitch is clipped to it (plant.apply_end_stop), so
    ``|theta| <= end_stop`` and ``|omega| <= 2 end_stop``; without one they are unbounded. The
    target stays within ``max(target_range, max |profile|)``. A relative margin of 1e-5 covers
    float32 rounding of the scaled values.
    """
    f, p = params.formulation, params.plant
    angle = float(np.where(f.normalize_observation, f.pitch_scale, 1.0))
    omega = float(np.where(f.normalize_observation, f.velocity_scale, 1.0))
    stop = float(p.end_stop)
    r_max = max(float(f.target_range), float(np.max(np.abs(np.asarray(f.profile)))))
    high = np.array([stop / angle, 2.0 * stop / omega, r_max / angle], np.float64)
    return (high * (1.0 + 1e-5)).astype(np.float32)  # inf stays inf


class Aero2PitchEnv(gymnasium.Env):
    """The Aero 2 pitch task of one formulation as a gymnasium environment.

    Args:
        preset: a preset of ``configs/presets.toml`` (``"baseline"``, ``"new_setting"``, ...).
        params: an :class:`EnvParams` to use instead of ``preset`` and ``overrides``.
        render_mode: only ``None`` (no rendering).
        **overrides: field overrides for :func:`aero_jax.env.make_params`.

    ``info`` of a step (floats): ``voltage`` applied [V], ``theta`` reached [rad], ``target``
    shown when acting [rad], ``deviation`` |theta - target| [rad], ``penalty`` the std of the
    normalised voltage over the penalty window. ``info`` of a reset is empty.
    ``self.state`` is the :class:`EnvState` (JAX arrays) for inspection.
    """

    metadata = {"render_modes": [], "render_fps": 10}

    def __init__(self, preset: str = "baseline", params: EnvParams | None = None,
                 render_mode: str | None = None, **overrides: Any):
        if render_mode is not None:
            raise ValueError(f"{ENV_ID}: render_mode must be None (no rendering), got {render_mode!r}")
        self.render_mode = None
        if params is None:
            params = env_lib.make_params(preset, where=ENV_ID, **overrides)
        elif overrides:
            raise ValueError(f"{ENV_ID}: give either params or overrides, not both")
        self.params = params
        self._noise_dim = env_lib.noise_dim(params)  # more uniforms when the plant is randomised
        # Device arrays once, here: Python-scalar leaves would be converted on every call.
        self._device_params = jax.tree.map(jnp.asarray, params)
        f = params.formulation
        bound = float(fm.action_bound(f, np))
        self.action_space = spaces.Box(-bound, bound, shape=(1,), dtype=np.float32)
        high = observation_bounds(params)
        self.observation_space = spaces.Box(-high, high, shape=(3,), dtype=np.float32)
        self.state: EnvState | None = None

    def _noise(self) -> np.ndarray:
        # Uniforms in [0, 1) as float32, like jax.random.uniform in env.reset/env.step.
        return self.np_random.random(self._noise_dim, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``(obs [3] float32, {})``: a new episode drawn from ``np_random``."""
        super().reset(seed=seed)
        obs, self.state = _jit_reset(self._noise(), self._device_params)
        return np.array(obs, dtype=np.float32), {}

    def step(self, action):
        """Apply ``action`` (shape ``(1,)`` or ``()``, clipped to the Box) for one 0.1 s step.

        Returns ``(obs [3] float32, reward float, terminated bool, truncated bool, info)``.
        """
        if self.state is None:
            raise RuntimeError(f"{ENV_ID}: call reset() before step()")
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (1,):
            raise ValueError(f"{ENV_ID}: action must have one element, got shape {np.shape(action)}")
        self.state, packed = _jit_step(self._noise(), self.state, a[0], self._device_params)
        packed = np.asarray(packed, dtype=np.float64)
        obs = packed[:3].astype(np.float32)
        info = {k: float(v) for k, v in zip(_INFO_KEYS, packed[6:])}
        return obs, float(packed[3]), bool(packed[4]), bool(packed[5]), info


def _register() -> None:
    if ENV_ID not in gymnasium.registry:
        # max_episode_steps=None: the formulation truncates itself (module docstring).
        gymnasium.register(id=ENV_ID, entry_point="aero_jax.gym:Aero2PitchEnv",
                           max_episode_steps=None, disable_env_checker=False)


_register()
