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
* The horizon is the formulation's ``episode_steps``, applied by the JAX env itself with
  TimeLimit's semantics (``truncated=True``, ``terminated=False`` at that step), and
  ``env.spec.max_episode_steps`` reports it (800 for the Baseline, 1,000,000 for the New
  setting's continuing task): the id is registered without a horizon, so that ``gymnasium.make``
  wraps no second TimeLimit at another one (``make(..., max_episode_steps=N)`` still adds
  gymnasium's, and a shorter N then cuts episodes at N).

Rendering: ``render_mode="rgb_array"`` draws each state as a ``[320, 320, 3]`` uint8 image
(numpy only, no plotting library): the beam at its pitch with a rotor at each end (dark), the
target pitch (a green dashed line through the pivot), the range of +-the pitch limit (grey
ticks) and the last applied voltage (a bar below, red for +, blue for -, full width at
``max_voltage``). ``"human"`` shows the same frames in a matplotlib window. So
``gymnasium.wrappers.RecordVideo`` records videos (it needs moviepy, the ``video`` extra), and
``python -m aero_jax.tools.video`` writes a GIF of a trained policy on the 80 s profile.

Spaces: observation ``Box((3,), float32)`` = (theta, theta - theta_prev, r), in rad, rad per
step and rad, or divided by (pitch_scale, velocity_scale, pitch_scale) when normalised;
action ``Box((1,), float32)`` of +-1 when ``normalize_action`` else +-max_voltage volts.
"""

from __future__ import annotations

import dataclasses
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


FRAME_SIZE = 320
"""Height and width of a rendered frame [px] (a multiple of 16, as video encoders want)."""
_BEAM, _TARGET, _LIMIT, _PLUS, _MINUS, _FRAME = (
    (40, 40, 48),
    (0, 150, 60),
    (170, 170, 170),
    (215, 40, 40),
    (40, 90, 215),
    (120, 120, 120),
)


def draw_frame(
    theta: float,
    target: float,
    voltage: float,
    max_voltage: float,
    pitch_limit: float = np.pi / 2,
    size: int = FRAME_SIZE,
) -> np.ndarray:
    """One frame ``[size, size, 3]`` uint8 of the Aero 2 seen from the side.

    ``theta`` (pitch [rad], positive nose up: counter-clockwise), ``target`` [rad] (the green
    dashed line), ``voltage`` [V] (the bar below the pivot, its length ``|voltage| /
    max_voltage`` of half the width, red for positive, blue for negative), ``pitch_limit``
    [rad] (grey ticks at +-it, none when infinite). Pure numpy.
    """
    img = np.full((size, size, 3), 255, np.uint8)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) + 0.5
    cx, cy, arm = size / 2, size * 0.42, size * 0.38

    def along(angle):
        """Signed distance along and across the direction ``angle`` from the pivot [px]."""
        c, s = np.cos(angle), np.sin(angle)
        return (x - cx) * c - (y - cy) * s, (x - cx) * s + (y - cy) * c

    if np.isfinite(pitch_limit):
        for sign in (1, -1):
            u, v = along(sign * pitch_limit)
            img[(np.abs(v) < 1.5) & (np.abs(u) > arm * 1.05) & (np.abs(u) < arm * 1.2)] = _LIMIT
    u, v = along(target)
    img[(np.abs(v) < 1.5) & (np.abs(u) < arm * 1.15) & ((u // 8) % 2 == 0)] = _TARGET
    u, v = along(theta)
    img[(np.abs(v) < 4) & (np.abs(u) < arm)] = _BEAM
    for end in (1, -1):  # the rotors
        img[(u - end * arm) ** 2 + v**2 < (size * 0.035) ** 2] = _BEAM
    img[(x - cx) ** 2 + (y - cy) ** 2 < 36] = _FRAME  # the pivot
    # The voltage bar: a frame of the full +-max_voltage range, the bar from the middle.
    top, bottom, half = int(size * 0.86), int(size * 0.92), size * 0.42
    fill = float(np.clip(voltage / max_voltage, -1, 1)) * half if max_voltage > 0 else 0.0
    bar = (y >= top) & (y < bottom) & (x >= cx + min(fill, 0.0)) & (x < cx + max(fill, 0.0))
    img[bar] = _PLUS if fill > 0 else _MINUS
    edge = (((np.abs(y - top) < 1) | (np.abs(y - bottom) < 1)) & (np.abs(x - cx) <= half)) | (
        ((np.abs(x - cx + half) < 1) | (np.abs(x - cx - half) < 1) | (np.abs(x - cx) < 1)) & (y >= top) & (y < bottom)
    )
    img[edge] = _FRAME
    return img


class Aero2PitchEnv(gymnasium.Env):
    """The Aero 2 pitch task of one formulation as a gymnasium environment.

    Args:
        preset: a preset of ``configs/presets.toml`` (``"baseline"``, ``"new_setting"``, ...).
        params: an :class:`EnvParams` to use instead of ``preset`` and ``overrides``.
        render_mode: ``None``, ``"rgb_array"`` (:meth:`render` returns the frame of
            :func:`draw_frame`) or ``"human"`` (each reset and step shows it in a matplotlib
            window).
        **overrides: field overrides for :func:`aero_jax.env.make_params`.

    ``info`` of a step (floats): ``voltage`` applied [V], ``theta`` reached [rad], ``target``
    shown when acting [rad], ``deviation`` |theta - target| [rad], ``penalty`` the std of the
    normalised voltage over the penalty window. ``info`` of a reset is empty.
    ``self.state`` is the :class:`EnvState` (JAX arrays) for inspection.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}  # 10 fps: one frame per 0.1 s step

    def __init__(
        self,
        preset: str = "baseline",
        params: EnvParams | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"{ENV_ID}: render_mode {render_mode!r}; valid choices: None, "
                f"{', '.join(repr(m) for m in self.metadata['render_modes'])}"
            )
        self.render_mode = render_mode
        self._voltage = 0.0  # the last applied voltage [V], drawn by render()
        self._window = None  # "human": (figure, image) of matplotlib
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

    @property
    def spec(self):
        """The registered :class:`gymnasium.envs.registration.EnvSpec` with ``max_episode_steps``
        the formulation's ``episode_steps`` (the env truncates itself there: module docstring),
        unless a TimeLimit of ``gymnasium.make(..., max_episode_steps=N)`` set another."""
        spec = self._spec
        if spec is None or spec.max_episode_steps is not None:
            return spec
        return dataclasses.replace(spec, max_episode_steps=int(self.params.formulation.episode_steps))

    @spec.setter
    def spec(self, value) -> None:
        self._spec = value

    _spec = None

    def _noise(self) -> np.ndarray:
        # Uniforms in [0, 1) as float32, like jax.random.uniform in env.reset/env.step.
        return self.np_random.random(self._noise_dim, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``(obs [3] float32, {})``: a new episode drawn from ``np_random``."""
        super().reset(seed=seed)
        obs, self.state = _jit_reset(self._noise(), self._device_params)
        self._voltage = 0.0
        if self.render_mode == "human":
            self.render()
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
        self._voltage = info["voltage"]
        if self.render_mode == "human":
            self.render()
        return obs, float(packed[3]), bool(packed[4]), bool(packed[5]), info

    def frame(self) -> np.ndarray:
        """The current state drawn (:func:`draw_frame`): ``[320, 320, 3]`` uint8."""
        if self.state is None:
            raise RuntimeError(f"{ENV_ID}: call reset() before render()")
        f = self.params.formulation
        return draw_frame(
            float(self.state.plant.theta),
            float(self.state.target),
            self._voltage,
            float(f.max_voltage),
            float(f.pitch_limit),
        )

    def render(self):
        """``"rgb_array"``: the frame ``[320, 320, 3]`` uint8; ``"human"``: the frame shown in a
        matplotlib window (None); no render mode: None, with gymnasium's warning."""
        if self.render_mode is None:
            gymnasium.logger.warn(
                f"{ENV_ID}: render() without a render_mode; make the env with render_mode='rgb_array' or 'human'"
            )
            return None
        img = self.frame()
        if self.render_mode == "rgb_array":
            return img
        import matplotlib.pyplot as plt  # "human" only: the window

        if self._window is None:
            plt.ion()
            fig, ax = plt.subplots(figsize=(4, 4))
            ax.set_axis_off()
            fig.canvas.manager.set_window_title(ENV_ID) if fig.canvas.manager else None
            self._window = (fig, ax.imshow(img))
        fig, image = self._window
        image.set_data(img)
        fig.canvas.draw_idle()
        fig.canvas.flush_events()
        plt.pause(1.0 / self.metadata["render_fps"])
        return None

    def close(self) -> None:
        if self._window is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window[0])
            self._window = None


def _register() -> None:
    if ENV_ID not in gymnasium.registry:
        # max_episode_steps=None: the formulation truncates itself, and the env's spec says where
        # (Aero2PitchEnv.spec; module docstring).
        gymnasium.register(
            id=ENV_ID, entry_point="aero_jax.gym:Aero2PitchEnv", max_episode_steps=None, disable_env_checker=False
        )


_register()
