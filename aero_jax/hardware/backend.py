"""The hardware backend protocol: what the host loop needs from a device, and nothing more.

A backend is one Aero 2 pitch axis behind six calls. Angles in rad, voltages in V, times in s.

========================  =========================================================================
``open()``                connect; 0 V on both motors; zero the pitch encoder (the beam's rest pose
                          becomes 0 rad); arm the safety net (the HIL watchdog) but leave the
                          amplifier disabled
``enable()``              start the watchdog, then enable the amplifier (in that order: the
                          amplifier is never on without a watchdog)
``read() -> Reading``     one immediate sensor sample; also reloads the watchdog (Quanser: "at the
                          top of the control loop, just after reading the sensors")
``write_voltage(v)``      motor 0 gets ``+v``, motor 1 ``-v`` (the two rotors act in opposition)
``disable()``             0 V, amplifier disabled, watchdog stopped (nothing left to guard)
``close()``               release the device; idempotent
========================  =========================================================================

Two implementations: :class:`aero_jax.hardware.quanser.QuanserBackend` (the real device through
Quanser's HIL API) and :class:`aero_jax.hardware.sim.SimBackend` (a numpy twin with noise,
latency and fault injection). Neither clips the voltage for the caller: the host loop's safety
layer (:mod:`aero_jax.hardware.safety`) does, once, for both.

Errors a backend raises are subclasses of :class:`HardwareFault`; the host loop turns every
one of them (and every other exception) into the safe stop: 0 V, amplifier disabled, device
closed, in that order.

The host loop never calls a backend directly: :class:`TimedBackend` runs every call in a
worker thread with a deadline, so a device that stops answering becomes a
:class:`BackendTimeout` (a fault, and the safe stop) instead of a host that hangs.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
from typing import Protocol, runtime_checkable


@dataclasses.dataclass(frozen=True)
class Reading:
    """One sensor sample."""

    pitch: float
    """Pitch angle [rad], positive nose up, 0 at the pose the encoder was zeroed in."""
    stamp: float
    """When the sample was taken [s] on the backend's clock. Two readings with the same stamp
    are the same sample (a stale read)."""
    counts: int | None = None
    """Raw pitch encoder counts, where the backend has them (2880 per revolution)."""


class HardwareFault(RuntimeError):
    """Base class of the faults that stop a run safely."""


class SensorReadError(HardwareFault):
    """A sensor read failed or returned nothing."""


class StaleReadError(HardwareFault):
    """A read returned the same sample as the previous one."""


class StuckSensorError(HardwareFault):
    """The pitch reading has not changed for many steps while the drive varied."""


class ModelDisagreement(StuckSensorError):
    """The reading stayed put where the plant model says the beam cannot rest under the applied
    drive (:mod:`aero_jax.hardware.model_check`): a frozen sensor, or a wrong zero."""


class WatchdogExpired(HardwareFault):
    """The device's watchdog expired: the host did not reload it in time."""


class OverrunLimitExceeded(HardwareFault):
    """Too many control periods overran their deadline."""


class BackendTimeout(HardwareFault):
    """A backend call did not return within its deadline (a device that stopped answering)."""


class ImplausibleReading(HardwareFault):
    """A pitch reading no plant can produce: outside the beam's travel, or a jump between two
    periods faster than the beam can move (an encoder slip, a glitch, a wrong zero)."""


class AmplifierFault(HardwareFault):
    """The amplifier reports a fault, or is off while the host drives it (read-back)."""


class ZeroMismatch(HardwareFault):
    """At start-up the beam at rest does not read the rest pitch it was zeroed at (a wrong zero,
    an encoder that slipped, a beam that was moving or held when the encoder was zeroed)."""


class RecoveryLimitExceeded(HardwareFault):
    """The beam failed to come back too many times in a row (settle timeouts, or safety stops
    right after each episode start): the zero is wrong or the device changed."""


@runtime_checkable
class Backend(Protocol):
    """One Aero 2 pitch axis (see the module docstring for the contract of each call)."""

    name: str

    def open(self) -> None: ...

    def enable(self) -> None: ...

    def read(self) -> Reading: ...

    def write_voltage(self, voltage: float) -> None: ...

    def disable(self) -> None: ...

    def close(self) -> None: ...


DEFAULT_CALL_TIMEOUT_S = 1.0
"""Deadline of one read, write, enable or disable [s]. A USB HIL call takes about 1 ms; one that
takes a second is a device that stopped answering (the HIL watchdog has cut the drive by then)."""
SLOW_CALL_FACTOR = 10.0
"""``open`` and ``close`` get this many times the deadline (10 s by default): the driver may
enumerate the USB device."""


class _Worker:
    """One daemon thread that runs submitted calls in order."""

    def __init__(self, name: str):
        self.jobs = queue.SimpleQueue()
        self.thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self.thread.start()

    def _loop(self):
        while True:
            job = self.jobs.get()
            if job is None:
                return
            fn, args, box, done = job
            try:
                box.append((True, fn(*args)))
            except BaseException as err:  # handed to the caller, raised there
                box.append((False, err))
            done.set()


class TimedBackend:
    """``backend`` with every call bounded by a deadline (see the module docstring).

    Each call runs on a worker thread while the caller waits at most ``timeout_s`` [s]
    (``slow_timeout_s``, default ``SLOW_CALL_FACTOR * timeout_s``, for ``open`` and ``close``); a call
    that misses its deadline raises
    :class:`BackendTimeout` here and its worker is abandoned (a daemon thread: it may never
    return), so the next call, the safe stop's included, gets a fresh worker. The wait is on
    the caller's thread (under the device commands Ctrl-C is recorded and acted on at the next
    period, :mod:`aero_jax.hardware.interrupts`, so a wait ends at its deadline at the latest).
    ``timeout_s <= 0`` calls directly.

    A call that is still running on an abandoned worker may overlap the next call; that risk is
    taken because the alternative, waiting, is a host that hangs with the amplifier on.
    """

    def __init__(self, backend, timeout_s: float = DEFAULT_CALL_TIMEOUT_S, slow_timeout_s: float | None = None):
        self.inner = backend
        self.name = backend.name
        self.timeout_s = float(timeout_s)
        slow = SLOW_CALL_FACTOR * self.timeout_s if slow_timeout_s is None else float(slow_timeout_s)
        self.slow_timeout_s = max(slow, self.timeout_s)
        self._worker = None
        self.abandoned = 0
        """Workers given up on after a missed deadline."""

    def _call(self, what: str, timeout: float, *args):
        fn = getattr(self.inner, what)
        if self.timeout_s <= 0:
            return fn(*args)
        if self._worker is None:
            self._worker = _Worker(f"{self.name}-backend")
        box, done = [], threading.Event()
        self._worker.jobs.put((fn, args, box, done))
        if not done.wait(timeout):
            self._worker = None  # stuck in the call: the next call starts a new thread
            self.abandoned += 1
            raise BackendTimeout(
                f"{self.name}: {what}() did not return within {timeout:g} s (the device stopped answering)"
            )
        ok, value = box[0]
        if not ok:
            raise value
        return value

    def open(self) -> None:
        self._call("open", self.slow_timeout_s)

    def enable(self) -> None:
        self._call("enable", self.timeout_s)

    def read(self) -> Reading:
        return self._call("read", self.timeout_s)

    def write_voltage(self, voltage: float) -> None:
        self._call("write_voltage", self.timeout_s, voltage)

    def disable(self) -> None:
        self._call("disable", self.timeout_s)

    def close(self) -> None:
        try:
            self._call("close", self.slow_timeout_s)
        finally:
            worker, self._worker = self._worker, None
            if worker is not None:
                worker.jobs.put(None)  # let an idle worker end
