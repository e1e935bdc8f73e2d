"""The hardware twin: a numpy Aero 2 behind the backend protocol, for tests and rehearsal.

The physics is a line-for-line numpy port of :func:`aero_jax.task.plant.step` (same
:class:`~aero_jax.task.plant.Aero2Params`, same RK4 with the input held, same end-stop projection
after every sub-step); ``tests/test_hardware_parity.py`` checks it against the JAX plant to
float32 tolerance. It runs in Python floats (float64) because one scalar step in plain Python
is several times cheaper than a ``jit`` dispatch, and the host loop calls it every 0.1 s of
simulated time.

What makes it a *hardware* twin rather than the training model:

* time: the plant advances when it is read, by the time that passed on the shared clock since
  the previous read, under the voltages in effect in between (a write takes effect at
  ``write time + latency_s``). With the fake clock and ``latency_s = k * 0.1`` that is exactly
  "the voltage is applied k steps late"; with ``latency_s = 0`` it is exactly ``plant.step``;
* the encoder: Gaussian noise on the angle, then quantisation to 2880 counts per revolution
  (0.125 deg), as the real pitch encoder reports it;
* an optional parameter mismatch (multiplicative factors on any ``Aero2Params`` field);
* the amplifier gate (0 V while disabled) and a watchdog like the HIL one: if the host does not
  read within ``watchdog_timeout`` s while the amplifier is enabled, the drive drops to 0 V,
  the amplifier is disabled and the next read raises ``WatchdogExpired``;
* fault injection (:class:`Faults`): a dropped read, stale reads, a stuck encoder, stalls that
  overrun the period, a device that stops answering (every call hangs), a permanent encoder
  slip (60 deg) or jump (10 deg), a sign flip of the reading, an amplifier that trips (read
  back as on the HIL card's fault input), and a full disk under the logs (``Faults.log_fail_at``,
  applied by :class:`~aero_jax.hardware.logs.DiskFull`).
  :func:`parse_fault` maps the command line's ``--fault NAME[@READ]`` onto them.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading

import numpy as np

from aero_jax.hardware.backend import AmplifierFault, Reading, SensorReadError, WatchdogExpired
from aero_jax.task.plant import Aero2Params

COUNTS_PER_REV = 2880
"""Pitch encoder counts per revolution (docs/plant.md: 2 pi counts / 2880, 0.125 deg)."""
RAD_PER_COUNT = 2.0 * math.pi / COUNTS_PER_REV

_TIME_EPS = 1e-9
"""Segments shorter than this [s] are float noise of the deadline arithmetic, not time."""


# --------------------------------------------------------------------------------------
# The plant, ported from aero_jax/task/plant.py (keep the two in step; the parity test checks)
# --------------------------------------------------------------------------------------


class NumpyPlant:
    """The constants of :class:`Aero2Params` as Python floats and the ODE of ``plant.py``.

    State is a tuple ``(theta [rad], theta_dot [rad/s], rotor [rad/s])``.
    """

    def __init__(self, p: Aero2Params):
        self.params = p
        jeq = float(p.Jr) + float(p.Jprop) + float(p.Jhub)
        self._rotor_in = float(p.kt) / float(p.Rm) / jeq  # (kt/Rm) / Jeq
        self._km = float(p.km)
        self._kd = float(p.kd) / jeq
        self._thrust = (
            float(p.Dt) * float(p.thrust_scale) * float(p.kt_p) * (1.0 + float(p.reverse_thrust_ratio)) / float(p.Jp)
        )
        self.dead_zone = float(p.dead_zone)
        self._friction = float(p.pitch_friction) / float(p.Jp)  # speed lost per second [rad/s^2]
        self._damp = float(p.Dp) / float(p.Jp)
        self._grav = float(p.Mb) * float(p.g) * float(p.Dm) / float(p.Jp)
        self.end_stop = float(p.end_stop)
        self.restitution = float(p.restitution)
        self.dt = float(p.dt)
        self.substeps = int(p.substeps)

    def derivatives(self, theta, theta_dot, rotor, voltage):
        """``plant.derivatives``: d/dt of (theta, theta_dot, rotor) under ``voltage`` [V]."""
        rotor_dot = self._rotor_in * (voltage - self._km * rotor) - self._kd * rotor
        theta_ddot = self._thrust * rotor - self._damp * theta_dot - self._grav * math.sin(theta)
        return theta_dot, theta_ddot, rotor_dot

    def rk4(self, x, voltage, h):
        """``plant.rk4_step``: one classical RK4 step of ``h`` [s] with the input held."""
        t0, w0, r0 = x
        a1, b1, c1 = self.derivatives(t0, w0, r0, voltage)
        a2, b2, c2 = self.derivatives(t0 + 0.5 * h * a1, w0 + 0.5 * h * b1, r0 + 0.5 * h * c1, voltage)
        a3, b3, c3 = self.derivatives(t0 + 0.5 * h * a2, w0 + 0.5 * h * b2, r0 + 0.5 * h * c2, voltage)
        a4, b4, c4 = self.derivatives(t0 + h * a3, w0 + h * b3, r0 + h * c3, voltage)
        k = h / 6.0
        return (
            t0 + k * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
            w0 + k * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
            r0 + k * (c1 + 2.0 * c2 + 2.0 * c3 + c4),
        )

    def end_stop_projection(self, x):
        """``plant.apply_end_stop``: clip the pitch to the travel, reflect outward velocity."""
        theta, theta_dot, rotor = x
        if theta > self.end_stop:
            theta = self.end_stop
            if theta_dot > 0.0:
                theta_dot = -self.restitution * theta_dot
        elif theta < -self.end_stop:
            theta = -self.end_stop
            if theta_dot < 0.0:
                theta_dot = -self.restitution * theta_dot
        return theta, theta_dot, rotor

    def effective_voltage(self, voltage):
        """``plant.effective_voltage``: the motor dead band."""
        return math.copysign(max(abs(voltage) - self.dead_zone, 0.0), voltage) if voltage else 0.0

    def friction_projection(self, before, x, h):
        """``plant.apply_pitch_friction``: Coulomb friction after a frictionless sub-step."""
        if self._friction <= 0.0:
            return x
        theta, theta_dot, rotor = x
        speed = max(abs(theta_dot) - self._friction * h, 0.0)
        if speed == 0.0 and before[1] == 0.0:
            theta = before[0]  # stuck: the beam did not break away
        return theta, math.copysign(speed, theta_dot), rotor

    def substep(self, x, voltage, h):
        """One sub-step: RK4, pitch friction, end stop (``plant.step``'s order)."""
        return self.end_stop_projection(self.friction_projection(x, self.rk4(x, voltage, h), h))

    def integrate(self, x, voltage, duration):
        """Advance ``x`` by ``duration`` [s] at constant ``voltage`` [V], sub-steps of about
        ``dt / substeps`` (exactly ``plant.step`` when ``duration == dt``)."""
        h_nominal = self.dt / self.substeps
        n = max(1, int(round(duration / h_nominal)))
        h = duration / n
        voltage = self.effective_voltage(voltage)
        for _ in range(n):
            x = self.substep(x, voltage, h)
        return x

    def step(self, x, voltage):
        """``plant.step``: one sample time ``dt`` under a zero-order-held ``voltage`` [V]."""
        h = self.dt / self.substeps
        voltage = self.effective_voltage(voltage)
        for _ in range(self.substeps):
            x = self.substep(x, voltage, h)
        return x


def with_mismatch(p: Aero2Params, mismatch: dict[str, float] | None) -> Aero2Params:
    """``p`` with each named field multiplied by its factor (``{"Jp": 1.1}``: 10 % more inertia)."""
    if not mismatch:
        return p
    names = {f.name for f in dataclasses.fields(Aero2Params)}
    for k in mismatch:
        if k not in names or k == "substeps":
            raise ValueError(
                f"sim mismatch: unknown Aero2Params field {k!r}; valid: {', '.join(sorted(names - {'substeps'}))}"
            )
    return p.replace(**{k: float(getattr(p, k)) * float(v) for k, v in mismatch.items()})


# --------------------------------------------------------------------------------------
# The twin
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class Faults:
    """Faults to inject, indexed by read number (0 = the first read after ``open``)."""

    drop_read_at: int | None = None
    """This read raises ``SensorReadError`` (a failed read)."""
    stale_from: int | None = None
    """From this read, ``stale_count`` reads return the previous sample unchanged."""
    stale_count: int = 1
    stuck_from: int | None = None
    """From this read on, the encoder reports the counts it had then (a stuck sensor)."""
    overrun_from: int | None = None
    """From this read, ``overrun_count`` reads stall the clock by ``overrun_s`` [s]."""
    overrun_count: int = 1
    overrun_s: float = 0.25
    hang_from: int | None = None
    """From this read on, every call (this read included, and the shutdown's) blocks for
    ``hang_s`` [s] of wall time or until :meth:`SimBackend.release`: a device that stopped
    answering."""
    hang_s: float = 3600.0
    slip_at: int | None = None
    """From this read on, the encoder reads ``slip_rad`` more than the beam's angle (a
    permanent slip of the encoder disc or a miscount burst)."""
    slip_rad: float = math.radians(60.0)
    jump_at: int | None = None
    """From this read on, the encoder reads ``jump_rad`` more (an offset that appears within one
    period at a rate the rate check allows: a miscount burst, a connector glitch)."""
    jump_rad: float = math.radians(10.0)
    flip_at: int | None = None
    """From this read on, the reading's sign is flipped (``-pitch``)."""
    amp_fault_at: int | None = None
    """At this read the amplifier trips (drive to 0 V, amplifier off) and reports its fault."""
    log_fail_at: int | None = None
    """After this many transition rows every write to both logs fails with ENOSPC (a full
    disk); not a backend fault: :class:`~aero_jax.hardware.logs.DiskFull` applies it."""

    def active(self, start, count, k) -> bool:
        return start is not None and start <= k < start + count


FAULT_NAMES = {
    "drop": "a failed read (SensorReadError)",
    "stale": "3 reads return the previous sample (StaleReadError)",
    "stuck": "the encoder freezes (StuckSensorError once the drive varies)",
    "overrun": "every read from then on stalls 0.25 s, a host too slow for the period (OverrunLimitExceeded "
    "after --max-overruns)",
    "watchdog": "one 0.8 s stall with the amplifier on (WatchdogExpired)",
    "hang": "every call from then on blocks (BackendTimeout; the shutdown's calls time out too)",
    "slip": "the encoder slips +60 deg for good (ImplausibleReading)",
    "jump": "the encoder reads +10 deg more for good, within one period (ImplausibleReading)",
    "flip": "the reading's sign flips for good (ImplausibleReading once the beam is 3 deg off 0)",
    "amp": "the amplifier trips and reports a fault (AmplifierFault)",
    "logfail": "both logs fail with ENOSPC after READ transition rows (the run stops safely)",
}
"""The faults ``--fault NAME[@READ]`` can inject into the twin, and what each does."""
DEFAULT_FAULT_READ = 20
"""The read number of ``--fault NAME`` without ``@READ`` (2 s into the run)."""


_SHARED_FIELDS = {"overrun": "overrun", "watchdog": "overrun"}
"""Faults that set the same fields of :class:`Faults` (both are stalls): one of them per run."""


def parse_faults(texts) -> Faults:
    """:class:`Faults` of every ``--fault NAME[@READ]``; ``ValueError`` for an unknown name, a
    name given twice (the second replaced the first, silently) or two faults that set the same
    fields (``overrun`` and ``watchdog``)."""
    faults, seen = Faults(), {}
    for text in texts:
        name = str(text).partition("@")[0].strip().lower()
        key = _SHARED_FIELDS.get(name, name)
        if key in seen:
            raise ValueError(
                f"--fault {text}: {'the same fault' if seen[key] == name else seen[key]} is already "
                f"given ({seen[key]!r}); give each fault once (overrun and watchdog are both stalls: "
                f"one of them)"
            )
        seen[key] = name
        faults = parse_fault(text, faults)
    return faults


def parse_fault(text: str, faults: Faults | None = None) -> Faults:
    """``faults`` (default: none) with ``NAME[@READ]`` added; ``READ``: the read number (one
    per 0.1 s period, 0 = the first read after open). Raises ``ValueError`` naming the valid
    names."""
    faults = faults or Faults()
    name, _, at = str(text).partition("@")
    name = name.strip().lower()
    if name not in FAULT_NAMES:
        raise ValueError(
            f"--fault: unknown fault {name!r} in {text!r}; valid: {', '.join(FAULT_NAMES)} (as NAME or NAME@READ)"
        )
    if at:
        try:
            k = int(at)
        except ValueError:
            k = -1
        if k < 0:
            raise ValueError(f"--fault: READ in {text!r} must be an integer >= 0 (the read number)")
    else:
        k = DEFAULT_FAULT_READ
    fields = {
        "drop": dict(drop_read_at=k),
        "stale": dict(stale_from=k, stale_count=3),
        "stuck": dict(stuck_from=k),
        "overrun": dict(overrun_from=k, overrun_count=10**9, overrun_s=0.25),
        "watchdog": dict(overrun_from=k, overrun_count=1, overrun_s=0.8),
        "hang": dict(hang_from=k),
        "slip": dict(slip_at=k),
        "jump": dict(jump_at=k),
        "flip": dict(flip_at=k),
        "amp": dict(amp_fault_at=k),
        "logfail": dict(log_fail_at=k),
    }[name]
    return dataclasses.replace(faults, **fields)


@dataclasses.dataclass
class SimConfig:
    """The twin's departures from the ideal model. Angles in rad, times in s."""

    sensor_noise_std: float = math.radians(0.0625)
    """Std of Gaussian noise on the measured angle before quantisation [rad] (half a count)."""
    quantize: bool = True
    """Report the angle in whole encoder counts (2880 per revolution)."""
    latency_s: float = 0.02
    """Dead time from a voltage write to its effect on the motors [s] (k steps: k * 0.1)."""
    mismatch: dict = dataclasses.field(default_factory=dict)
    """Multiplicative factors on ``Aero2Params`` fields: the twin's plant vs. the model's."""
    initial_theta: float = 0.0
    """True pitch at ``open`` [rad] (the encoder is zeroed there, as on the device)."""
    watchdog_timeout: float = 0.5
    """Longest gap between reads while the amplifier is enabled [s]; 0 disables it."""
    seed: int = 0
    """Seed of the sensor noise."""
    faults: Faults = dataclasses.field(default_factory=Faults)

    @classmethod
    def ideal(cls, **kw) -> "SimConfig":
        """No noise, no quantisation, no latency: the JAX model exactly (for parity tests)."""
        return cls(**{"sensor_noise_std": 0.0, "quantize": False, "latency_s": 0.0, **kw})


class SimBackend:
    """A numpy Aero 2 on ``clock`` (see the module docstring). ``plant``: the model's
    :class:`Aero2Params`, before ``config.mismatch`` is applied.

    ``calls`` keeps the last ``record_calls`` backend calls as ``(name, value, time)`` so that
    tests can check the order of a shutdown.
    """

    name = "sim"

    def __init__(self, plant: Aero2Params, clock, config: SimConfig | None = None, record_calls: int = 256):
        self.config = config or SimConfig()
        self.clock = clock
        self.plant = NumpyPlant(with_mismatch(plant, self.config.mismatch))
        self.calls = collections.deque(maxlen=record_calls)
        self._rng = np.random.default_rng(self.config.seed)
        self.state = (float(self.config.initial_theta), 0.0, 0.0)
        self.is_open = False
        self.amp_enabled = False
        self.watchdog_running = False
        self.watchdog_expired = False
        self.n_reads = 0
        self.commanded = 0.0
        """The last voltage written [V]."""
        self._applied = 0.0  # the written voltage in effect at self._t (after the latency)
        self._pending = collections.deque()  # (effective time, voltage), in time order
        self._t = None
        self._last_reload = None
        self._last_reading = None
        self._stuck_counts = None
        self._zero = 0.0
        self._hanging = False
        self._release = threading.Event()
        self.amp_fault = False
        """The amplifier tripped (``Faults.amp_fault_at``); cleared by ``enable``."""

    # --- protocol -----------------------------------------------------------------------

    def open(self) -> None:
        self._hang("open")
        self._record("open", None)
        self._t = self.clock.now()
        self.is_open = True
        self._set_voltage(0.0)  # start-up: 0 V first
        self._zero = self.state[0]  # zero the encoder where the beam is
        self._record("zero_encoder", None)

    def enable(self) -> None:
        self._hang("enable")
        self._require_open()
        self._advance_to(self.clock.now())
        if self.config.watchdog_timeout > 0:
            self.watchdog_expired = False
            self.watchdog_running = True
            self._last_reload = self.clock.now()
        self.amp_enabled = True
        self.amp_fault = False
        self._record("enable", None)

    def read(self) -> Reading:
        self._require_open()
        k = self.n_reads
        self.n_reads += 1
        f = self.config.faults
        if f.hang_from is not None and k >= f.hang_from:
            self._hanging = True
        self._hang("read")
        if f.active(f.overrun_from, f.overrun_count, k):
            self.clock.stall(f.overrun_s)
        now = self.clock.now()
        self._advance_to(now)
        if self.watchdog_expired:
            self._record("read", "watchdog expired")
            raise WatchdogExpired(f"sim: watchdog expired ({self.config.watchdog_timeout} s without a read)")
        if f.amp_fault_at is not None and k == f.amp_fault_at and self.amp_enabled:
            self._applied = 0.0  # what a tripped amplifier does: its output stage turns off
            self._pending.clear()
            self.amp_enabled = False
            self.amp_fault = True
            self._record("amp_fault", None)
        if self.amp_fault:  # the read-back of the amplifier's fault input, as QuanserBackend's
            self._record("read", "amplifier fault")
            raise AmplifierFault("sim: the amplifier reports a fault (it turned itself off)")
        if f.drop_read_at is not None and k == f.drop_read_at:
            self._record("read", "dropped")
            raise SensorReadError(f"sim: injected failed read at read {k}")
        if f.active(f.stale_from, f.stale_count, k) and self._last_reading is not None:
            self._record("read", "stale")
            return self._last_reading
        if self.watchdog_running:
            self._last_reload = now
        offset = (f.slip_rad if f.slip_at is not None and k >= f.slip_at else 0.0) + (
            f.jump_rad if f.jump_at is not None and k >= f.jump_at else 0.0
        )
        counts, pitch = self._measure(offset, flip=f.flip_at is not None and k >= f.flip_at)
        if f.stuck_from is not None and k >= f.stuck_from:
            if self._stuck_counts is None:
                self._stuck_counts = (counts, pitch)
            counts, pitch = self._stuck_counts
        reading = Reading(pitch=pitch, stamp=now, counts=counts)
        self._last_reading = reading
        return reading

    def write_voltage(self, voltage: float) -> None:
        self._hang("write_voltage")
        self._require_open()
        self._set_voltage(float(voltage))

    def disable(self) -> None:
        """Amplifier off first (then nothing can drive the motors whatever follows), then 0 V,
        then the watchdog stopped: Quanser's order in :class:`QuanserBackend`."""
        self._hang("disable")
        if not self.is_open:
            return
        self._advance_to(self.clock.now())
        self.amp_enabled = False
        self._set_voltage(0.0)
        self.watchdog_running = False
        self._record("disable", None)

    def close(self) -> None:
        self._hang("close")
        if self.is_open:
            self._advance_to(self.clock.now())
        self.is_open = False
        self.amp_enabled = False
        self.watchdog_running = False
        self._record("close", None)

    # --- internals ----------------------------------------------------------------------

    def release(self) -> None:
        """End an injected hang (tests: let the abandoned calls return)."""
        self._release.set()

    def _hang(self, what):
        if self._hanging and not self._release.is_set():
            self._record(what, "hanging")
            self._release.wait(self.config.faults.hang_s)

    @property
    def drive(self) -> float:
        """The voltage on motor 0 right now [V] (0 while the amplifier is off)."""
        return self._applied if self.amp_enabled else 0.0

    def _record(self, name, value):
        self.calls.append((name, value, self.clock.now()))

    def _require_open(self):
        if not self.is_open:
            raise SensorReadError("sim: the backend is not open")

    def _set_voltage(self, voltage):
        now = self.clock.now()
        self._advance_to(now)
        self.commanded = voltage
        self._record("write_voltage", voltage)
        if self.config.latency_s > 0.0:
            self._pending.append((now + self.config.latency_s, voltage))
        else:
            self._applied = voltage

    def _integrate(self, until):
        length = until - self._t
        if length > _TIME_EPS:
            self.state = self.plant.integrate(self.state, self.drive, length)
        self._t = max(self._t, until)

    def _advance_to(self, t_end):
        """Integrate the plant from the last instant to ``t_end`` [s], applying the pending
        voltage changes at their times and a watchdog expiry at its time."""
        if self._t is None:
            self._t = t_end
            return
        expiry = None
        if self.watchdog_running and self.amp_enabled and self._last_reload is not None:
            expiry = self._last_reload + self.config.watchdog_timeout
        while True:
            next_event = self._pending[0][0] if self._pending else math.inf
            if expiry is not None and expiry <= min(next_event, t_end):
                self._integrate(expiry)
                # What the HIL watchdog does: outputs to their expiration states (0 V,
                # amplifier off), and the card refuses access until it is cleared.
                self._applied = 0.0
                self._pending.clear()
                self.amp_enabled = False
                self.watchdog_running = False
                self.watchdog_expired = True
                self._record("watchdog_expired", None)
                expiry = None
                continue
            if next_event <= t_end + _TIME_EPS:
                t_event, v = self._pending.popleft()
                self._integrate(t_event)
                self._applied = v
                continue
            break
        self._integrate(t_end)

    def _measure(self, slip: float = 0.0, flip: bool = False):
        theta = self.state[0] - self._zero + slip
        theta = -theta if flip else theta
        if self.config.sensor_noise_std > 0.0:
            theta += float(self._rng.normal(0.0, self.config.sensor_noise_std))
        if not self.config.quantize:
            return None, theta
        counts = int(round(theta / RAD_PER_COUNT))
        return counts, counts * RAD_PER_COUNT
