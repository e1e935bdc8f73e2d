"""Safety on the host: limits, the stuck-sensor check, and the one safe-stop sequence.

Everything that can end a run ends it through :func:`safe_stop`: 0 V, amplifier disabled
(the backend's ``disable``: amplifier off, 0 V again, watchdog stopped), device closed, in that
order. Every step is attempted whatever the one before did (raised, hung, was interrupted); a
second Ctrl-C or a SIGTERM during the sequence is held and ignored; the log is written after
the actions, and a log write that fails (a full disk) cannot stop them. The HIL watchdog
(:mod:`aero_jax.hardware.quanser`) covers what the host cannot: a process that dies or hangs.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import logging
import math
import signal
import threading

import numpy as np

from aero_jax.hardware.backend import (
    DEFAULT_CALL_TIMEOUT_S,
    HardwareFault,
    ImplausibleReading,
    StuckSensorError,
)

log = logging.getLogger("aero_jax.hardware")

ABSOLUTE_MAX_VOLTAGE = 24.0
"""The Aero 2 amplifier's maximum output [V] (User Manual: +-24 V maximum, +-18 V recommended)."""
QUANSER_RECOMMENDED_VOLTAGE = 18.0


@dataclasses.dataclass
class SafetyConfig:
    """Host-side limits. Angles in rad, voltages in V, durations in control periods."""

    max_voltage: float = ABSOLUTE_MAX_VOLTAGE
    """User voltage limit [V]; the applied voltage is clamped to +-min(this, 24)."""
    pitch_limit: float = math.radians(55.0)
    """|pitch| >= this: 0 V at once and the episode ends (a safety stop). Below the plant
    model's assumed 60 deg end stop; set it below your device's mechanical limit."""
    stop_mode: str = "terminate"
    """How a safety stop ends the episode for the learner. ``"terminate"`` (default): as the
    formulation's termination, no bootstrap, the step's reward from ``formulation.reward``
    with ``terminated=True`` scaled by min(steps left, ``stop_cap``). ``"truncate"``: as a
    time limit, bootstrapped from V(final obs), ordinary reward; the agent then pays nothing
    for reaching the limit and gets the recovery for free (on the twin it learned to hit the
    limit about every 19 steps: see the README)."""
    stop_cap: float = 100.0
    """Cap of the termination scaling at a safety stop [steps]: 100 = 1 / (1 - gamma) with
    SB3's gamma 0.99, the discounted worth of staying at the limit for the rest of the
    episode (the paper's "scaled by the remaining time steps", discounted). The formulation's
    own cap (inf: the literal 1e6 steps) is known to collapse learning."""
    max_overruns: int = 10
    """Overruns allowed per phase (one rollout or one evaluation) before a safe stop."""
    watchdog_timeout: float = 0.5
    """HIL watchdog timeout [s]: the longest the host may go without a read while driving."""
    stuck_steps: int = 50
    """A reading unchanged for this many periods while the drive varied is a stuck sensor;
    0 disables the check."""
    stuck_voltage_std: float = 3.0
    """... where "varied" means the std of the applied voltage over those periods >= this [V]."""
    stuck_fast_steps: int = 8
    """The fast stuck-sensor check: a reading unchanged while the mean applied voltage over the
    last this-many periods (0.8 s) differs by at least ``stuck_voltage_shift`` from its mean over
    the first this-many periods of the unchanged run (a sustained change of the drive by that
    much moves the beam by many encoder counts within a second: a frozen reading under it is a
    sensor the policy is driving blind). Means, not the span: a drive chattering at several Hz
    averages out and may leave the beam within one count. 0 disables it; the slow std check
    above still runs."""
    stuck_voltage_shift: float = 3.0
    """... the shift of the mean drive [V], which must also end at least this far from 0 (a drive
    that stays inside a motor dead band moves nothing). On the twin 3 V held moves the beam by a
    count within 2-3 periods even behind a 2.5 V dead band, and 3 V holds about 34 deg."""
    model_check_steps: int = 5
    """The model check (:mod:`aero_jax.hardware.model_check`): a reading within one count for this
    many periods where the plant model, under the applied drive, says no plant near it can rest
    is a frozen sensor or a wrong zero (:class:`~aero_jax.hardware.backend.ModelDisagreement`).
    It sees a sensor frozen under a *constant* drive, which the stuck checks above cannot. 0: off."""
    model_check_factor: float = 1.5
    """... the thrust and the gravity torque of the unit may each differ from the model's by this
    factor either way (1 < factor)."""
    model_check_volts: float = 1.0
    """... and the drive may lose this much to a dead band [V]."""
    zero_tol: float = math.radians(5.0)
    """Start-up check: the beam at rest at 0 V must read within this of the rest pitch it was
    zeroed at (0) [rad]; otherwise the zero is refused (:class:`ZeroMismatch`). 0 disables it."""
    rest_tol: float = math.radians(0.5)
    """... and must be at rest: its readings over the check span at most this [rad]."""
    start_check_steps: int = 5
    """... over this many periods at 0 V (0.5 s)."""
    max_settle_timeouts: int = 2
    """Settle timeouts in a row that end the run (:class:`RecoveryLimitExceeded`): a beam that
    does not come back at 0 V (a wrong zero) would otherwise be retried for hours. 0: no limit."""
    max_quick_stops: int = 10
    """Safety stops in a row, each within ``QUICK_STOP_STEPS`` periods of its episode's start,
    that end the run (the beam reads beyond the limit as soon as it is driven). 0: no limit."""
    max_pitch_rate: float = 6.0
    """Fastest plausible pitch rate [rad/s]: a reading that moved faster than this since the
    previous one is an :class:`ImplausibleReading` (an encoder slip). The twin's plant reaches
    1.7 rad/s under 24 V bang-bang at its resonance; 6 rad/s leaves a factor 3.5 for mismatch,
    and a 60 deg slip within one 0.1 s period (10.5 rad/s) is caught. 0 disables the check."""
    max_pitch_reading: float = math.radians(125.0)
    """Largest plausible |pitch| reading [rad]: the beam's whole travel (2 x 60 deg) plus a
    margin, wherever the encoder was zeroed. 0 disables the check."""
    call_timeout_s: float = DEFAULT_CALL_TIMEOUT_S
    """Deadline of one backend call [s] (:class:`~aero_jax.hardware.backend.TimedBackend`); a
    missed one is a fault. 0 disables the deadlines."""
    settle_tol: float = math.radians(1.0)
    """Settled: |pitch| <= this [rad] ..."""
    settle_rate: float = math.radians(0.25)
    """... and |pitch change| <= this [rad per period] ..."""
    settle_steps: int = 10
    """... for this many periods in a row."""
    settle_timeout_steps: int = 600
    """Give up settling after this many periods (60 s), log it and go on."""
    recover_pitch: float = math.radians(40.0)
    """After a safety stop in a formulation with random initial pitch, a new episode starts
    once |pitch| has stayed <= this [rad] for ``settle_steps`` periods at 0 V (the beam need
    not rest: any pose in the initial-pitch range is a valid start, and waiting for the lightly
    damped beam to rest takes about 25 s)."""

    def __post_init__(self):
        if not 0.0 < self.max_voltage <= ABSOLUTE_MAX_VOLTAGE:
            raise ValueError(f"safety: max_voltage must be in (0, {ABSOLUTE_MAX_VOLTAGE}] V, got {self.max_voltage}")
        if not 0.0 < self.pitch_limit < math.pi / 2 + 1e-9:
            raise ValueError(f"safety: pitch_limit must be in (0, pi/2] rad, got {self.pitch_limit}")
        if self.stop_mode not in ("terminate", "truncate"):
            raise ValueError(f"safety: stop_mode must be 'terminate' or 'truncate', got {self.stop_mode!r}")
        if not self.stop_cap >= 1.0:
            raise ValueError(f"safety: stop_cap must be >= 1 step, got {self.stop_cap}")
        if self.max_overruns < 0:
            raise ValueError(f"safety: max_overruns must be >= 0, got {self.max_overruns}")
        if not (math.isfinite(self.model_check_factor) and self.model_check_factor > 1.0):
            raise ValueError(f"safety: model_check_factor must be a finite number > 1, got {self.model_check_factor}")
        if not (math.isfinite(self.model_check_volts) and 0.0 <= self.model_check_volts <= ABSOLUTE_MAX_VOLTAGE):
            raise ValueError(
                f"safety: model_check_volts must be in [0, {ABSOLUTE_MAX_VOLTAGE:g}] V, got {self.model_check_volts}"
            )
        for name in (
            "stuck_fast_steps",
            "model_check_steps",
            "start_check_steps",
            "max_settle_timeouts",
            "max_quick_stops",
        ):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"safety: {name} must be >= 0 (0: off), got {getattr(self, name)}")
        for name in ("stuck_voltage_shift", "zero_tol", "rest_tol"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"safety: {name} must be a finite number >= 0, got {v}")
        for name in ("max_pitch_rate", "max_pitch_reading", "call_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"safety: {name} must be a finite number >= 0 (0: off), got {v}")

    @property
    def voltage_limit(self) -> float:
        return min(ABSOLUTE_MAX_VOLTAGE, float(self.max_voltage))

    def clamp(self, voltage: float) -> float:
        """The voltage that may reach the motors [V]: finite and within +-voltage_limit."""
        v = float(voltage)
        if not math.isfinite(v):
            return 0.0  # a NaN action must not become a drive command
        lim = self.voltage_limit
        return min(lim, max(-lim, v))


QUICK_STOP_STEPS = 3
"""A safety stop within this many periods of its episode's start counts towards
``SafetyConfig.max_quick_stops``."""


class StuckDetector:
    """Raises :class:`StuckSensorError` when the same reading repeats ``steps`` times in a row
    while the applied voltage over those periods has a std >= ``voltage_std`` [V], or
    while the mean voltage of the last ``fast_steps`` periods differs from that of the run's first
    ``fast_steps`` by >= ``voltage_shift`` [V] and is itself that far from 0 (the fast check,
    ``SafetyConfig.stuck_fast_steps``:
    with the std check alone a stuck sensor drove the twin's beam for 15-30 s before it was caught).

    The beam can legitimately hold still (at rest under 0 V, or holding a target under a
    steady voltage); it cannot stay within one encoder count while the drive swings by volts
    for seconds. A policy that chatters fast enough to average out (several Hz) could trip it:
    raise ``steps`` or disable it (0) if it does.
    """

    def __init__(self, steps: int, voltage_std: float, fast_steps: int = 0, voltage_shift: float = math.inf):
        self.steps = int(steps)
        self.voltage_std = float(voltage_std)
        self.fast_steps = int(fast_steps)
        self.voltage_shift = float(voltage_shift)
        self.reset()

    def reset(self) -> None:
        self._last = None
        self._n = 0
        self._first: list[float] = []
        self._run = collections.deque(maxlen=max(self.steps, self.fast_steps, 1))

    def update(self, value, voltage: float) -> None:
        if self.steps <= 0 and self.fast_steps <= 0:
            return
        if value != self._last:
            self._last = value
            self._run.clear()
            self._first, self._n = [], 0
        v = float(voltage)
        self._run.append(v)
        self._n += 1
        k = self.fast_steps
        if len(self._first) < k:
            self._first.append(v)
        if k > 0 and self._n >= 2 * k:
            before = sum(self._first) / k
            now = sum(list(self._run)[-k:]) / k
            if abs(now - before) >= self.voltage_shift and abs(now) >= self.voltage_shift:
                raise StuckSensorError(
                    f"pitch reading {value} unchanged for {self._n} periods while the mean drive moved from "
                    f"{before:.1f} V to {now:.1f} V (by and to >= {self.voltage_shift:g} V over {k} periods): "
                    f"the sensor is stuck, the drive was blind"
                )
        if 0 < self.steps <= self._n and float(np.std(self._run)) >= self.voltage_std:
            raise StuckSensorError(
                f"pitch reading {value} unchanged for {self._n} periods while the voltage "
                f"varied (std {np.std(self._run):.1f} V >= {self.voltage_std} V)"
            )


class PlausibilityCheck:
    """Raises :class:`ImplausibleReading` for a pitch no plant can produce.

    Two tests per reading: ``|pitch| <= max_reading`` [rad] (the beam's travel), and, against
    the previous reading, ``|pitch - prev| <= max_rate * (stamp - prev_stamp) + slack`` with
    ``slack`` four encoder counts, 0.5 deg (quantisation and sensor noise: two readings of a
    beam at rest can differ by two counts, and a fake clock puts them 0 s apart). :meth:`reset` forgets the previous
    reading (after a pause the beam moved unobserved; the gap in the stamps covers it anyway).
    """

    SLACK = 4 * 2.0 * math.pi / 2880  # four counts of the pitch encoder [rad]

    def __init__(self, max_rate: float, max_reading: float):
        self.max_rate = float(max_rate)
        self.max_reading = float(max_reading)
        self.reset()

    def reset(self) -> None:
        self._prev = None

    def update(self, pitch: float, stamp: float) -> None:
        if self.max_reading > 0 and abs(pitch) > self.max_reading:
            raise ImplausibleReading(
                f"pitch reading {math.degrees(pitch):.2f} deg is outside the beam's travel "
                f"(|pitch| <= {math.degrees(self.max_reading):.0f} deg): encoder fault or slip"
            )
        if self.max_rate > 0 and self._prev is not None:
            prev_pitch, prev_stamp = self._prev
            dt = max(float(stamp) - float(prev_stamp), 0.0)
            jump = abs(pitch - prev_pitch)
            if jump > self.max_rate * dt + self.SLACK:
                raise ImplausibleReading(
                    f"pitch jumped {math.degrees(jump):.2f} deg in {dt * 1e3:.0f} ms "
                    f"({math.degrees(prev_pitch):.2f} -> {math.degrees(pitch):.2f} deg; the beam moves "
                    f"at most {self.max_rate:g} rad/s): encoder slip or glitch"
                )
        self._prev = (float(pitch), float(stamp))


def describe_exit(exc: BaseException | None) -> str:
    """The reason a run ended, for the event log."""
    if exc is None:
        return "normal end"
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted (Ctrl-C)"
    if isinstance(exc, SystemExit):
        return f"terminated (exit {exc.code})"
    if isinstance(exc, HardwareFault):
        return f"{type(exc).__name__}: {exc}"
    return f"exception {type(exc).__name__}: {exc}"


SHUTDOWN_STEPS = ("0 V written", "amplifier disabled", "device closed")
"""The safe stop's steps, in order (``amplifier disabled`` is the backend's ``disable``:
amplifier off, 0 V, watchdog stopped)."""
_HELD_SIGNALS = tuple(
    getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT") if hasattr(signal, name)
)
"""Every catchable signal that ends the process by default (a closed terminal's SIGHUP included)."""


@contextlib.contextmanager
def hold_signals():
    """Ctrl-C (SIGINT) and SIGTERM are recorded and dropped while inside; the previous handlers
    come back on exit. Yields the list of the signal numbers that arrived. Outside the main
    thread (where Python cannot set handlers) it holds nothing."""
    arrived: list[int] = []
    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in _HELD_SIGNALS:
            try:
                old[sig] = signal.signal(sig, lambda signum, frame: arrived.append(signum))
            except (ValueError, OSError):  # pragma: no cover - a platform without it
                pass
    try:
        yield arrived
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _quiet(events, *args, **fields) -> None:
    """``events(*args, **fields)``, swallowing any failure (a full disk must not stop the
    shutdown; the ``logging`` mirror gets a line if it can)."""
    try:
        events(*args, **fields)
    except BaseException as err:  # noqa: BLE001 - nothing may escape the stop sequence
        try:
            log.error("event log write failed during shutdown: %r (event %s)", err, args[:1])
        except BaseException:  # noqa: BLE001
            pass


def safe_stop(backend, events, reason: str) -> list[str]:
    """0 V, amplifier disabled, device closed, in that order; returns the steps that failed.

    Every step is attempted whatever the previous one did: any exception is caught
    (``KeyboardInterrupt`` and ``SystemExit`` included), and a second Ctrl-C or a SIGTERM
    during the sequence is held and ignored (:func:`hold_signals`). A hung call is bounded by
    the backend's deadline (:class:`~aero_jax.hardware.backend.TimedBackend`). The log is
    written after all the actions, and a failing log write is swallowed.
    """
    actions = (lambda: backend.write_voltage(0.0), backend.disable, backend.close)
    outcome = []
    with hold_signals() as arrived:
        for name, fn in zip(SHUTDOWN_STEPS, actions):
            try:
                fn()
                outcome.append((name, None))
            except BaseException as err:  # noqa: BLE001 - keep going: the next step may still make it safe
                outcome.append((name, err))
        _quiet(events, "safe_stop", level=logging.WARNING if reason != "normal end" else logging.INFO, reason=reason)
        for name, err in outcome:
            if err is None:
                _quiet(events, "shutdown", step=name)
            else:
                _quiet(events, "shutdown_failed", level=logging.ERROR, step=name, error=repr(err))
        if arrived:
            _quiet(
                events,
                "signal_ignored",
                level=logging.WARNING,
                signals=[signal.Signals(s).name for s in arrived],
                note="during the safe stop",
            )
    return [name for name, err in outcome if err is not None]


class DeferInterrupt:
    """Hold Ctrl-C (SIGINT) and SIGTERM over a critical section, then deliver the first one.

    Used over the PPO update, the checkpoint and the metrics line together: the jitted update
    is never torn down mid-call (an interrupt inside XLA's compile ended in a segfault), and
    the checkpoint and ``metrics.jsonl`` always agree. On exit the first held signal goes to
    the handler that was there before (SIGINT's default raises ``KeyboardInterrupt``; SIGTERM
    without a Python handler becomes ``SystemExit(143)``). Outside the main thread it does
    nothing.
    """

    def __enter__(self):
        self.pending: int | None = None
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in _HELD_SIGNALS:
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame):
        if self.pending is None:
            self.pending = signum

    def __exit__(self, exc_type, exc, tb):
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        if self.pending is None or exc_type is not None:
            return False
        handler = self._old.get(self.pending)
        if callable(handler):
            handler(self.pending, None)  # raises (KeyboardInterrupt, the CLI's SystemExit)
        if self.pending == getattr(signal, "SIGINT", None):
            raise KeyboardInterrupt
        if handler == signal.SIG_IGN:
            return False
        raise SystemExit(128 + self.pending)
