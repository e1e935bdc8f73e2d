"""The real-time step: a fixed 0.1 s period that includes the agent's own compute time.

After SenseAct (``senseact/rtrl_base_env.py``): the loop reads the sensors at a deadline, the
agent computes and writes its action, and :meth:`Ticker.wait` then sleeps until shortly before
the next deadline and busy-waits the rest (``time.sleep`` alone overshoots by up to a
scheduler quantum, about 1 ms on Linux and up to 15 ms on Windows). A period whose work ends
after its deadline is an *overrun*: it is counted, logged, and the schedule is re-anchored at
the late instant rather than caught up with a burst of short periods (a burst would hand the
agent observations closer than 0.1 s apart, which it was never trained on). More than
``max_overruns`` overruns within one phase (a rollout or an evaluation) raise
:class:`~aero_jax.hardware.backend.OverrunLimitExceeded`, which stops the run safely.

Two clocks share one interface: :class:`RealClock` (``time.perf_counter``) and
:class:`FakeClock`, whose time moves only when the loop waits (or a fault injects a stall), so
a ``--no-realtime`` run on the sim backend goes as fast as the CPU allows with the same
arithmetic of deadlines.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

from aero_jax.hardware.backend import OverrunLimitExceeded


class RealClock:
    """Wall-clock time [s] from ``time.perf_counter``."""

    realtime = True

    def __init__(self, spin_s: float = 0.002):
        self.spin_s = spin_s
        """Busy-wait this long [s] before each deadline instead of sleeping."""

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, deadline: float) -> None:
        """Sleep to ``spin_s`` before ``deadline`` [s], then spin to it."""
        remaining = deadline - time.perf_counter()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < deadline:
            pass

    def stall(self, seconds: float) -> None:
        """Lose ``seconds`` [s] (fault injection: a slow read or a long pause)."""
        time.sleep(seconds)


class FakeClock:
    """Simulated time [s]: advances only in :meth:`sleep_until` and :meth:`stall`."""

    realtime = False

    def __init__(self, start: float = 0.0):
        self.t = float(start)

    def now(self) -> float:
        return self.t

    def sleep_until(self, deadline: float) -> None:
        self.t = max(self.t, float(deadline))

    def stall(self, seconds: float) -> None:
        self.t += float(seconds)


@dataclasses.dataclass
class TickStats:
    """What one :meth:`Ticker.wait` saw."""

    overrun: bool
    late_s: float
    """How far past its deadline the period's work ended [s] (<= 0: on time)."""


class Ticker:
    """Deadlines every ``period`` [s] on ``clock``; see the module docstring.

    ``on_overrun(step, late_s)`` is called for each overrun (the host loop logs it).
    """

    def __init__(
        self, clock, period: float = 0.1, max_overruns: int = 10, on_overrun: Callable[[int, float], None] | None = None
    ):
        if period <= 0:
            raise ValueError(f"Ticker: period must be > 0 s, got {period}")
        self.clock = clock
        self.period = float(period)
        self.max_overruns = int(max_overruns)
        self.on_overrun = on_overrun
        self.deadline = None
        self.ticks = 0
        self.overruns_total = 0
        self.overruns_phase = 0

    def start(self) -> None:
        """Anchor the schedule now (after a pause: the update, a settle, a restart)."""
        self.deadline = self.clock.now()

    def new_phase(self) -> None:
        """Reset the per-phase overrun budget (each rollout and each evaluation gets one)."""
        self.overruns_phase = 0

    def wait(self) -> TickStats:
        """Wait for the next deadline; count an overrun if it has already passed."""
        if self.deadline is None:
            self.start()
        target = self.deadline + self.period
        now = self.clock.now()
        late = now - target
        self.ticks += 1
        if late > 0.0:
            # Re-anchor at the late instant: the next period is a full period from now.
            self.deadline = now
            self.overruns_total += 1
            self.overruns_phase += 1
            if self.on_overrun is not None:
                self.on_overrun(self.ticks, late)
            if self.overruns_phase > self.max_overruns:
                raise OverrunLimitExceeded(
                    f"{self.overruns_phase} overruns of the {self.period * 1e3:.0f} ms period in this "
                    f"phase (limit {self.max_overruns}); last one {late * 1e3:.1f} ms late"
                )
            return TickStats(True, late)
        self.clock.sleep_until(target)
        self.deadline = target
        return TickStats(False, late)
