"""The environment on the host: the real-time loop around a backend, and the formulation.

Two layers:

* :class:`Device` owns the backend for a run: start-up on ``__enter__``, the safe stop on
  ``__exit__`` (whatever the exit: the end, Ctrl-C, an exception, a fault), the real-time
  :class:`~aero_jax.hardware.realtime.Ticker`, the safety clamp, the sensor checks (failed,
  stale, non-finite, stuck, implausible), every backend call under a deadline
  (:class:`~aero_jax.hardware.backend.TimedBackend`) and the logs. One control period is :meth:`Device.period`: write
  the voltage, wait for the deadline, read.
* :class:`HostEnv` is the problem formulation on top: observation scaling, targets, reward,
  action penalty and termination, every one of them a call of the functions in
  :mod:`aero_jax.task.formulation` with ``xp=numpy`` on the same :class:`Formulation` data the JAX
  environment uses, in the same order as :func:`aero_jax.env.step_with_noise`. There is no
  second copy of any formula here; ``tests/test_hardware_parity.py`` checks the observations
  and rewards against the JAX environment on the same trajectory.

What the device cannot do and the JAX environment does, and what happens instead:

* reset the beam: an episode starts from wherever the beam is. At every reset of a
  formulation without random initial pitch (whose episodes start at 0 deg from rest) the
  device first *settles*: 0 V until the beam rests near 0 deg. With random initial pitch a
  new episode starts where the beam is, after a safety stop once 0 V has brought it back
  within the initial-pitch range (``SafetyConfig.recover_pitch``);
* pause time: while the PPO update runs, the motors get 0 V and the amplifier is disabled;
  the episode then continues (same target, time and penalty window) from a fresh reading,
  with the velocity measured over one 0 V period;
* stop at the pitch limit: at ``safety.pitch_limit`` (below the mechanical stop) the loop
  writes 0 V at once and ends the episode. By default (``SafetyConfig.stop_mode``) the
  learner sees it as the formulation's termination, no bootstrap, with the reward of
  ``formulation.reward(terminated=True)`` and the scaling capped at ``stop_cap`` = 1/(1 -
  gamma) steps; ``"truncate"`` makes it a bootstrapped time limit with the ordinary reward
  (an agent then learns to use the stop as a free reset).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import jax
import numpy as np

from aero_jax.hardware.backend import RecoveryLimitExceeded, SensorReadError, StaleReadError, TimedBackend, ZeroMismatch
from aero_jax.hardware.interrupts import INTERRUPTS
from aero_jax.hardware.model_check import ModelCheck
from aero_jax.hardware.realtime import Ticker
from aero_jax.hardware.safety import (
    QUICK_STOP_STEPS,
    PlausibilityCheck,
    SafetyConfig,
    StuckDetector,
    _quiet,
    describe_exit,
    hold_signals,
    safe_stop,
)
from aero_jax.task import formulation as fm
from aero_jax.task.env import NOISE_DIM, EnvParams
from aero_jax.task.plant import Aero2Params

DEVICES_OPENED: list[str] = []
"""Every device this process began to open: a fault before the first says "nothing was driven"."""
INCOMPLETE_STOPS: list[list[str]] = []
"""The failed steps of every safe stop in this process that could not complete (a hung or unplugged
backend): the commands' exit status says so, never "stopped safely" (:mod:`aero_jax.hardware.cli`)."""


def _host_formulation(f: fm.Formulation) -> fm.Formulation:
    """The formulation pytree with numpy leaves, for the ``xp=numpy`` calls.

    Leaves take JAX's dtypes (float32, int32, bool) so that the host computes what the JAX
    environment computes, not a float64 variant of it. In numpy only (``canonicalize_dtype`` is
    the rule ``jnp.asarray`` applies, without its dispatch): built with the amplifier on (an
    evaluation inside training), JAX's first-call overhead delayed the next period by up to
    0.96 s, past the 0.5 s watchdog.
    """
    return jax.tree.map(lambda x: np.asarray(x, dtype=jax.dtypes.canonicalize_dtype(np.asarray(x).dtype)), f)


class Device:
    """A backend in a real-time loop with its safety layer and logs (see the module docstring).

    ``transitions``: a :class:`~aero_jax.hardware.logs.TransitionLog`; ``events``: an
    :class:`~aero_jax.hardware.logs.EventLog` (any callable ``events(name, level=, **fields)``).
    ``backend`` is wrapped in a :class:`TimedBackend` with ``safety.call_timeout_s``;
    ``raw_backend`` is the one passed in.
    """

    def __init__(self, backend, clock, safety: SafetyConfig, transitions, events, period: float = 0.1, plant=None):
        self.raw_backend = backend
        self.backend = TimedBackend(backend, safety.call_timeout_s)
        self.clock = clock
        self.safety = safety
        self.transitions = transitions
        self.events = events
        self.ticker = Ticker(clock, period, safety.max_overruns, on_overrun=self._log_overrun)
        self.stuck = StuckDetector(
            safety.stuck_steps, safety.stuck_voltage_std, safety.stuck_fast_steps, safety.stuck_voltage_shift
        )
        self.plausible = PlausibilityCheck(safety.max_pitch_rate, safety.max_pitch_reading)
        # The model the check compares with: the run's (``plant``), else the nominal Aero 2.
        self.model_check = ModelCheck(
            plant if plant is not None else Aero2Params(),
            safety.model_check_steps,
            safety.model_check_factor,
            safety.model_check_volts,
            dt=period,
        )
        self.theta = 0.0
        """Latest pitch reading [rad]."""
        self.prev_theta = 0.0
        """The reading one period before it [rad]."""
        self.voltage = 0.0
        """Voltage last written [V]."""
        self.enabled = False
        self.opened = False
        """``backend.open()`` returned: before that nothing was driven (a failed open is not a stop
        that could not complete: an unplugged board, a wrong id, a hang in the card's open)."""
        self.closed = False
        self.exit_reason = None
        self._stamp = None
        self._t_read = clock.now()
        self.last_tick = None
        self.last_compute_s = 0.0
        self.safety_stops = 0
        self.settle_timeouts_in_a_row = 0
        self.quick_stops_in_a_row = 0

    # --- life cycle ---------------------------------------------------------------------

    def __enter__(self) -> "Device":
        # A Ctrl-C whose KeyboardInterrupt was lost in the start-up (a gc callback of JAX's
        # compiles) ends the command here, before anything is opened or driven.
        INTERRUPTS.check()
        try:
            self.events(
                "startup",
                backend=self.backend.name,
                voltage_limit=self.safety.voltage_limit,
                pitch_limit_deg=round(math.degrees(self.safety.pitch_limit), 3),
                realtime=getattr(self.clock, "realtime", None),
            )
            self.backend.open()
            self.opened = True
            DEVICES_OPENED.append(self.backend.name)
            self.events("opened", note="0 V written, pitch encoder zeroed, watchdog configured")
            self.resume(fresh_velocity=False)
            self.check_zero()
            self.hold(1, "hold")  # the first logged period: a fresh velocity, as every resume has
        except BaseException as err:
            self.shutdown(describe_exit(err))
            raise
        return self

    def __exit__(self, exc_type, exc, tb):
        self.shutdown(describe_exit(exc))
        return False

    def shutdown(self, reason: str) -> None:
        """The safe stop (idempotent); then a last ``phase=stop`` row in the transition log: the
        final 0 V write (``voltage_v`` 0, or blank if that write failed) and the last reading.
        Nothing here can raise: the logging after the stop swallows its own failures, and
        Ctrl-C / SIGTERM are held until it is done."""
        if self.closed:
            return
        self.closed = True
        self.exit_reason = reason
        with hold_signals():
            failed = safe_stop(self.backend, self.events, reason)
            if failed and self.opened:
                INCOMPLETE_STOPS.append(failed)
            self.voltage = 0.0
            self.enabled = False
            if self.transitions is not None:
                _quiet(self.log_row, phase="stop", step=0, voltage_v=None if "0 V written" in failed else 0.0)
                _quiet(self.transitions.sync)
            _quiet(
                self.events,
                "stopped",
                overruns=self.ticker.overruns_total,
                safety_stops=self.safety_stops,
                reason=reason,
                failed_steps=failed,
            )

    def pause(self, why: str) -> None:
        """0 V and the amplifier disabled (the watchdog with it), e.g. while PPO updates."""
        self.backend.write_voltage(0.0)
        self.voltage = 0.0
        self.backend.disable()
        self.enabled = False
        self.events("pause", level=logging.DEBUG, why=why)  # routine: every update, in events.jsonl
        if self.transitions is not None:
            self.transitions.sync()

    def resume(self, fresh_velocity: bool = True) -> None:
        """Enable the amplifier at 0 V and take fresh readings.

        ``fresh_velocity``: hold 0 V for one period so that ``theta - prev_theta`` is a real
        per-period velocity; False starts with ``prev_theta = theta`` (velocity 0, the JAX
        reset's convention), for a beam known to be at rest.
        """
        self.backend.write_voltage(0.0)
        self.voltage = 0.0
        self.backend.enable()
        self.enabled = True
        self.events("enabled", level=logging.DEBUG)
        self.ticker.start()
        self.stuck.reset()
        self.model_check.reset()  # the rotors stopped while the amplifier was off
        # No plausible.reset() here: the gap in the stamps over the pause widens the allowed
        # jump by what the beam can move meanwhile, and a slip during the pause is still caught.
        self._stamp = None
        reading = self._read()
        self.theta = self.prev_theta = reading.pitch
        if fresh_velocity:
            self.hold(1, "hold")

    def check_zero(self) -> None:
        """The start-up check of the zero: ``safety.start_check_steps`` periods at 0 V, over which
        the beam must rest (readings within ``rest_tol``) at the pitch it was zeroed at (within
        ``zero_tol`` of 0). The encoder is zeroed where the beam rests at open; a reading far
        from 0 right after is a zero that disagrees with the beam (an encoder slip, a beam held
        or swinging when it was zeroed), and every pitch the run would see is off by it: refused
        (:class:`ZeroMismatch`) before any drive. Its periods are recorded in the event log
        (``zero_checked``, or the refusal), not in the transition log, which begins as before with
        the hold that measures a fresh velocity (the identification cuts its windows from there)."""
        s = self.safety
        if s.zero_tol <= 0 or s.start_check_steps <= 0:
            return
        seen = [self.theta]
        for _ in range(s.start_check_steps):
            seen.append(self.period(0.0))
        worst = max(seen, key=abs)
        span = max(seen) - min(seen)
        if abs(worst) > s.zero_tol or span > s.rest_tol:
            why = (
                f"reads {math.degrees(worst):.2f} deg at 0 V right after the encoder was zeroed at rest "
                f"(tolerance {math.degrees(s.zero_tol):g} deg)"
                if abs(worst) > s.zero_tol
                else f"moved {math.degrees(span):.2f} deg at 0 V right after the encoder was zeroed (tolerance "
                f"{math.degrees(s.rest_tol):g} deg): it was not at rest"
            )
            raise ZeroMismatch(
                f"{self.backend.name}: the beam {why}; the zero disagrees with the beam's rest "
                f"pose, so the run is refused before any drive: let the beam hang at rest, check "
                f"the encoder, and start again"
            )
        self.events(
            "zero_checked",
            level=logging.DEBUG,
            periods=s.start_check_steps,
            pitch_deg=round(math.degrees(worst), 3),
            span_deg=round(math.degrees(span), 3),
        )

    def count_safety_stop(self, ep_step: int) -> None:
        """A safety stop at step ``ep_step`` of its episode; ``safety.max_quick_stops`` in a row,
        each within ``QUICK_STOP_STEPS`` of its episode's start, end the run."""
        self.safety_stops += 1
        self.quick_stops_in_a_row = self.quick_stops_in_a_row + 1 if ep_step < QUICK_STOP_STEPS else 0
        limit = self.safety.max_quick_stops
        if limit and self.quick_stops_in_a_row >= limit:
            raise RecoveryLimitExceeded(
                f"{self.quick_stops_in_a_row} safety stops in a row, each within {QUICK_STOP_STEPS} periods of "
                f"its episode's start (limit {limit}): the beam reads beyond the limit as soon as it is driven; "
                f"a wrong zero or a changed device, not learning: check the zero and the encoder"
            )

    # --- one period ---------------------------------------------------------------------

    def period(self, voltage: float):
        """Write ``voltage`` [V] (clamped), wait for the deadline, read. Returns the pitch [rad]."""
        INTERRUPTS.check()  # a Ctrl-C whose KeyboardInterrupt was lost stops the drive at the next period
        now = self.clock.now()
        self.last_compute_s = now - self._t_read
        v = self.safety.clamp(voltage)
        self.backend.write_voltage(v)
        self.voltage = v
        self.last_tick = self.ticker.wait()
        reading = self._read()
        self.prev_theta, self.theta = self.theta, reading.pitch
        return reading.pitch

    def stop_motors(self, why: str, level: int = logging.WARNING) -> None:
        """0 V now, without waiting for the period (the safety stop). ``level``: of the
        ``logging`` line (the event is in the event log whatever it is); a stop that is
        expected, such as a limit reached while learning, is not a warning."""
        self.backend.write_voltage(0.0)
        self.voltage = 0.0
        self.events("motors_stopped", level=level, why=why, pitch_deg=round(math.degrees(self.theta), 3))

    def hold(self, n: int, phase: str) -> None:
        """``n`` periods at 0 V, each logged."""
        for i in range(n):
            self.period(0.0)
            self.log_row(phase=phase, step=i)

    def settle(self, phase: str = "settle", mode: str = "rest") -> bool:
        """0 V until the beam is ready for a new start; False on timeout (logged).

        ``mode="rest"``: resting near 0 deg (``safety.settle_tol``, ``settle_rate``), the start
        of the evaluation profile and of fixed-initial-pitch episodes. ``mode="recover"``:
        within ``safety.recover_pitch`` of 0, moving or not (after a safety stop when the
        initial pitch is random anyway). Either must hold ``settle_steps`` periods in a row.
        """
        s = self.safety
        ok = 0
        for i in range(s.settle_timeout_steps):
            theta = self.period(0.0)
            self.log_row(phase=phase, step=i)
            if mode == "recover":
                ready = abs(theta) <= s.recover_pitch
            else:
                ready = abs(theta) <= s.settle_tol and abs(theta - self.prev_theta) <= s.settle_rate
            ok = ok + 1 if ready else 0
            if ok >= s.settle_steps:
                self.settle_timeouts_in_a_row = 0
                return True
        self.settle_timeouts_in_a_row += 1
        self.events(
            "settle_timeout",
            level=logging.WARNING,
            periods=s.settle_timeout_steps,
            mode=mode,
            pitch_deg=round(math.degrees(self.theta), 3),
            in_a_row=self.settle_timeouts_in_a_row,
        )
        if s.max_settle_timeouts and self.settle_timeouts_in_a_row >= s.max_settle_timeouts:
            raise RecoveryLimitExceeded(
                f"{self.settle_timeouts_in_a_row} settle timeouts in a row (limit {s.max_settle_timeouts}; "
                f"{s.settle_timeout_steps * self.ticker.period:g} s each at 0 V, last pitch reading "
                f"{math.degrees(self.theta):.1f} deg): the beam does not come back where the zero says it "
                f"rests; a wrong zero or a changed device: check the zero and the encoder"
            )
        return False

    def log_row(self, **row) -> None:
        """One transition-log row: the latest reading, the period's timing, and ``row``."""
        if self.transitions is None:
            return
        tick = self.last_tick
        fields = {
            "clock_s": self.clock.now(),
            "pitch_rad": self.theta,
            "voltage_v": self.voltage,
            "late_ms": None if tick is None else tick.late_s * 1e3,
            "compute_ms": self.last_compute_s * 1e3,
        }
        fields.update(row)
        self.transitions.write(**fields)

    # --- sensors ------------------------------------------------------------------------

    def _read(self):
        reading = self.backend.read()
        self._t_read = self.clock.now()
        if reading is None or reading.pitch is None or not math.isfinite(reading.pitch):
            raise SensorReadError(f"{self.backend.name}: read returned no valid pitch ({reading!r})")
        if self._stamp is not None and reading.stamp <= self._stamp:
            raise StaleReadError(
                f"{self.backend.name}: read returned the previous sample again (stamp {reading.stamp})"
            )
        self._stamp = reading.stamp
        # The host's clock, not the backend's stamp: the period arithmetic runs on it (and a
        # real card's stamps are wall time even under a test's fake clock).
        self.plausible.update(float(reading.pitch), self._t_read)
        self.stuck.update(reading.counts if reading.counts is not None else reading.pitch, self.voltage)
        self.model_check.update(float(reading.pitch), self.voltage if self.enabled else 0.0, self._t_read)
        return reading

    def _log_overrun(self, tick: int, late_s: float) -> None:
        self.events(
            "overrun",
            level=logging.WARNING,
            tick=tick,
            late_ms=round(late_s * 1e3, 3),
            in_phase=self.ticker.overruns_phase,
            limit=self.safety.max_overruns,
        )


@dataclasses.dataclass
class StepResult:
    """One transition on the device (scalars; ``obs`` is ``[3]`` float32)."""

    obs: np.ndarray
    """The observation after the step (the final observation if the episode ended)."""
    reward: float
    terminated: bool
    """The formulation's termination (|theta| >= pitch_limit), or a safety stop in
    ``stop_mode="terminate"``."""
    truncated: bool
    """The time limit, or a safety stop in ``stop_mode="truncate"``."""
    safety_stop: bool
    voltage: float
    """Voltage applied [V]."""
    theta: float
    """Pitch reached [rad]."""
    deviation: float
    """|theta - r| with r the target the action was chosen for [rad]."""
    penalty: float

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


class HostEnv:
    """The problem formulation of ``env_params`` on a :class:`Device` (module docstring).

    ``noise()`` returns ``NOISE_DIM`` uniforms per call with the slots of
    :func:`aero_jax.env.step_with_noise` (0: target redraw, 1: new target, 3: reset target);
    default: a numpy generator seeded with ``seed``.
    """

    def __init__(self, device: Device, env_params: EnvParams, noise=None, seed: int = 0):
        self.device = device
        self.env_params = env_params
        self.f = _host_formulation(env_params.formulation)
        # The reward of a safety stop in "terminate" mode: the formulation's termination rule,
        # with its scaling capped at safety.stop_cap (SafetyConfig.stop_mode).
        self.f_stop = self.f.replace(termination_remaining_cap=np.asarray(device.safety.stop_cap, np.float32))
        if noise is None:
            rng = np.random.default_rng(seed)
            noise = lambda: rng.random(NOISE_DIM, dtype=np.float32)  # noqa: E731
        self.noise = noise
        self.target = np.float32(0.0)
        self.time = 0
        self.history = np.zeros(fm.PENALTY_BUFFER, np.float32)

    # --- episodes -----------------------------------------------------------------------

    def reset_mode(self, after_safety_stop: bool) -> str | None:
        """How the device prepares a new episode: ``"rest"`` (settle near 0 deg: the fixed
        initial pitch of 0), ``"recover"`` (off the limit, after a safety stop, when the
        initial pitch is random) or None (start where the beam is)."""
        if not bool(self.f.random_initial_pitch):
            return "rest"
        return "recover" if after_safety_stop else None

    def start_episode(self, settle: str | None) -> np.ndarray:
        """A new episode from the beam's current pose (``fm.initial_target``); ``obs [3]``.

        ``settle``: None, ``"rest"`` or ``"recover"`` (:meth:`Device.settle`) first.
        """
        if settle:
            self.device.settle(mode=settle)
        u = self.noise()
        self.time = 0
        self.history = np.zeros(fm.PENALTY_BUFFER, np.float32)
        self.target = np.float32(fm.initial_target(self.f, u[3], np))
        return self.observe_now()

    def observe_now(self) -> np.ndarray:
        """The observation of the latest two readings and the current target, ``[3]``."""
        d = self.device
        return np.asarray(
            fm.observe(self.f, np.float32(d.theta), np.float32(d.prev_theta), self.target, np), np.float32
        )

    # --- one step -----------------------------------------------------------------------

    def step(self, action, phase: str = "train", iteration: int | None = None, step: int | None = None) -> StepResult:
        """Apply ``action`` (scalar or ``[1]``, action units) for one period.

        The same sequence as ``env.step_with_noise``: Box clip and scaling, penalty window,
        plant (the device), termination, reward, time, truncation, next target, observation.
        """
        f, d = self.f, self.device
        a = np.float32(np.asarray(action, np.float32).reshape(-1)[0])
        voltage = d.safety.clamp(fm.action_to_voltage(f, a, np))
        v32 = np.float32(voltage)
        history = fm.push_voltage(self.history, self.time, v32 / f.max_voltage, np)
        penalty = fm.penalty_std(f, history, self.time, np)

        prev = np.float32(d.theta)
        theta = np.float32(d.period(voltage))

        terminated = bool(np.abs(theta) >= f.pitch_limit)
        safety_stop = (not terminated) and abs(float(theta)) >= d.safety.pitch_limit
        if terminated or safety_stop:
            # While learning a limit is part of exploring (counted in train's iteration line);
            # in an evaluation it is the policy's crash: a warning.
            d.stop_motors(
                "pitch limit" if terminated else "safety pitch limit",
                level=logging.DEBUG if phase == "train" else logging.WARNING,
            )
            if safety_stop:
                d.count_safety_stop(self.time)
        elif self.time >= QUICK_STOP_STEPS:
            d.quick_stops_in_a_row = 0  # an episode that got going: the streak is broken
        stop_terminates = safety_stop and d.safety.stop_mode == "terminate"
        # The reward pairs the pitch reached with the target the agent was shown when it acted.
        deviation = float(np.abs(theta - self.target))
        reward = float(
            np.float32(
                fm.reward(
                    self.f_stop if stop_terminates else f,
                    theta,
                    self.target,
                    penalty,
                    terminated or stop_terminates,
                    f.episode_steps - self.time,
                    np,
                )
            )
        )
        terminated = terminated or stop_terminates
        time = self.time + 1
        truncated = (bool(time >= f.episode_steps) and not terminated) or (safety_stop and not stop_terminates)
        u = self.noise()
        target = np.float32(fm.next_target(f, self.target, time, u[0], u[1], np))
        obs = np.asarray(fm.observe(f, theta, prev, target, np), np.float32)

        d.log_row(
            phase=phase,
            iteration=iteration,
            step=step,
            ep_step=self.time,
            voltage_v=float(v32),
            target_rad=float(self.target),
            action=float(a),
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            safety_stop=safety_stop,
        )
        self.history, self.time, self.target = history, time, target
        return StepResult(
            obs=obs,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            safety_stop=safety_stop,
            voltage=float(v32),
            theta=float(theta),
            deviation=deviation,
            penalty=float(penalty),
        )
