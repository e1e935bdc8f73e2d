"""The model check: a reading that stays put where the plant model says the beam cannot rest.

A frozen encoder under a constant drive passed every other check (issue 38): a frozen reading
makes the observation, and so the policy's output, constant; the stuck-sensor checks of
:mod:`aero_jax.hardware.safety` wait for the drive to *vary*. The twin's beam then sat at the
+60 deg end stop under 11.2 V for 8.4 s while the reading said -33.5 deg.

The plant model knows better. A beam that reads the same pitch (within one encoder count) for
``steps`` periods is at rest, and a beam at rest balances its torques: the rotors' thrust
against gravity. :class:`ModelCheck` runs the model's rotor under the voltages actually
applied (its first-order response, exact per period) and asks, at every period of such a run,
whether *any* plant near the model could rest at the reading under that drive: the thrust
and the gravity torque each allowed a factor ``factor`` either way (a unit with half or twice
the model's thrust or centre-of-gravity offset), the drive allowed a dead band of ``volts``,
plus the model's pitch friction and a slack of ``SLACK`` rad/s^2 (about 4.7 deg of gravity
torque: bearing friction). When the smallest possible imbalance over the whole run exceeds
that, the model predicts the beam accelerating away at least that much, so it must have moved
``0.5 a t^2`` (several degrees, dozens of counts) while the reading stayed within one count:
:class:`~aero_jax.hardware.backend.ModelDisagreement`. The model's end stop is respected (a
beam held by the stop is at rest under any drive that pushes into it).

What it catches, besides a frozen sensor under drive: a wrong zero that the start-up check
could not see (a beam held still while the encoder was zeroed, released afterwards): at 0 V
the beam comes to rest far from the reading 0, where no plant without a drive can rest, and a
beam driven against the real end stop reads a pitch the model's stop is far from. What it
cannot catch: a reading frozen under a drive at which *some* plant within the bounds could rest at
the frozen pitch. A freeze with the beam at rest in a hold is one (the readings are those of a beam
at rest; the beam stays until the drive changes at the next target step, which the checks see); a
freeze before the beam settled is another, and that beam does move, to the rest pitch of the
constant voltage, unseen while the voltage is within the bounds' rest interval (docs/hardware.md
tabulates it: with the model exact and only the 0.1 rad/s^2 of friction, about +-5 deg). A drive
that changes by 3 V is the fast stuck-sensor check's.

The jump test (:meth:`ModelCheck._jump_check`) asks the same of three consecutive readings: the
change of the beam's mean speed between two periods is bounded by what any allowed plant's
acceleration can do under the drive.
"""

from __future__ import annotations

import collections
import math

from aero_jax.hardware.backend import ImplausibleReading, ModelDisagreement

COUNT_RAD = 2.0 * math.pi / 2880
"""One count of the pitch encoder [rad]: readings within it are 'the same pitch'."""
SLACK = 0.1
"""Imbalance always allowed [rad/s^2] on top of the model's pitch friction: Coulomb friction of
the bearing (the model has none), about 4.7 deg of gravity torque at the pivot. A beam that
stays within one count for 0.5 s accelerates by less than 0.04 rad/s^2 on average."""
MAX_STEPS = 30
"""The longest window the rest test looks back over [periods] (3 s)."""
STOP_STEPS = 2
"""The dynamic half: a reading that stops within one count for this many periods right after it
was moving, where no allowed plant could stop the beam that fast."""
STOP_TOL = math.radians(1.5)
"""... allowing this much [rad] for the velocity's quantisation (one count per period, two periods)
and the rotors' and the plant's lag."""
END_STOP_MARGIN = math.radians(2.0)
"""Within this of the model's end stop a reading at rest is accepted under any drive."""
JUMP_TOL = math.radians(1.5)
"""The jump test: the slack [rad] on a second difference of three readings, for their
quantisation and sensor noise (each reading within about 2.5 counts of the beam: 10 counts over
the four terms, 1.25 deg, rounded up)."""
JUMP_END_STOP = math.radians(8.0)
"""... off within this of the model's end stop: a beam striking the stop reverses in an instant
(after a safety stop at 55 deg it swings on into the stop at 60 deg at 0 V)."""


def _hull(*values) -> tuple[float, float]:
    return min(values), max(values)


class ModelCheck:
    """Raises :class:`ModelDisagreement` (see the module docstring). ``plant``: the model's
    :class:`~aero_jax.task.plant.Aero2Params` (the ``--plant`` one where given); ``steps``:
    periods of a reading at rest under an impossible drive (0: off); ``dt``: the period [s]."""

    def __init__(self, plant, steps: int = 5, factor: float = 1.5, volts: float = 1.0, dt: float | None = None):
        p = plant
        self.steps = int(steps)
        self.factor = float(factor)
        self.volts = float(volts)
        self.dt = float(p.dt if dt is None else dt)
        jeq = float(p.Jr) + float(p.Jprop) + float(p.Jhub)
        back = float(p.kt) * float(p.km) / float(p.Rm) + float(p.kd)
        self._rotor_rate = back / jeq  # 1/s: the rotor's first-order response
        self._rotor_gain = (float(p.kt) / float(p.Rm)) / back  # rad/s per effective volt at rest
        self._thrust = (
            float(p.Dt) * float(p.thrust_scale) * float(p.kt_p) * (1.0 + float(p.reverse_thrust_ratio)) / float(p.Jp)
        )  # rad/s^2 per rad/s
        self._grav = float(p.Mb) * float(p.g) * float(p.Dm) / float(p.Jp)  # rad/s^2 at sin = 1
        self._damp = float(p.Dp) / float(p.Jp)
        self._allowed = SLACK + float(p.pitch_friction) / float(p.Jp)
        self.dead_zone = float(p.dead_zone)
        self.end_stop = float(p.end_stop)
        self.reset()

    def reset(self) -> None:
        """Rotors at rest (after a pause with the amplifier off) and no run of readings."""
        self._rotor = 0.0  # the model's rotor under the applied voltages [rad/s]
        self._rotor_db = 0.0  # ... with the allowed dead band added
        self._run = collections.deque(maxlen=max(self.steps, STOP_STEPS, MAX_STEPS) + 1)
        self._before: float | None = None  # the reading before the current run [rad]
        self._path = collections.deque(maxlen=3)  # (reading [rad], stamp [s], thrust lo, hi) for the jump test

    def _effective(self, v: float, band: float) -> float:
        return math.copysign(max(abs(v) - band, 0.0), v) if v else 0.0

    def _advance(self, rotor: float, v_eff: float) -> tuple[float, float]:
        """The rotor's speed after one period at ``v_eff`` and its mean over the period [rad/s]."""
        target = self._rotor_gain * v_eff
        a_dt = self._rotor_rate * self.dt
        decay = math.exp(-a_dt)
        return target + (rotor - target) * decay, target + (rotor - target) * (1.0 - decay) / a_dt

    def _thrust_band(self, mean_full: float, mean_db: float) -> tuple[float, float]:
        """The thrust [rad/s^2] any allowed plant gets from the model rotors' mean speeds."""
        f = self.factor
        t_full, t_db = self._thrust * mean_full, self._thrust * mean_db
        return _hull(t_full / f, t_full * f, t_db / f, t_db * f)

    def _gravity_band(self, pitch: float) -> tuple[float, float]:
        g = self._grav * math.sin(pitch)
        return _hull(g / self.factor, g * self.factor)

    def _rest_is_possible(self, n: int) -> tuple[bool, float]:
        """Whether any allowed plant can produce the run's last ``n`` periods of readings (within
        one count), and the predicted departure beyond the tolerance [rad] when it cannot.

        The test is on the readings' second difference ``S = x_n - (n/m) x_m`` (``x_j``: the
        reading after period ``j`` less the first, ``m = n // 2``), which does not depend on the
        unknown velocity at the start: for accelerations ``a_j`` held over each period,
        ``S = sum_j w_j a_j`` with weights ``w_j >= 0`` (``dt^2 (n/m - 1)(j - 1/2)`` up to ``m``,
        ``dt^2 (n - j + 1/2)`` after): the last periods weigh little, so a drive that changed
        only at the end (the beam has not had time to move) does not count as disagreement."""
        rows = list(self._run)[-(n + 1) :]
        m, dt = max(n // 2, 1), self.dt
        p0 = rows[0][0]
        g_lo, g_hi = self._gravity_band(p0)
        s_lo = s_hi = 0.0
        for j in range(1, n + 1):
            w = dt * dt * ((n / m - 1.0) * (j - 0.5) if j <= m else (n - j + 0.5))
            s_lo += w * (rows[j][1] - g_hi - self._allowed)
            s_hi += w * (rows[j][2] - g_lo + self._allowed)
        measured = (rows[n][0] - p0) - (n / m) * (rows[m][0] - p0)
        tol = COUNT_RAD * (1.0 + n / m)  # each reading is within one count of the first
        off = max(s_lo - (measured + tol), (measured - tol) - s_hi, 0.0)
        return off <= 0.0, off

    def _at_end_stop(self, pitch: float) -> bool:
        return abs(pitch) >= self.end_stop - END_STOP_MARGIN

    def _stop_is_possible(self, thrust_lo: float, thrust_hi: float) -> bool:
        """Whether any allowed plant, arriving at the run's first reading at the speed the reading
        before it says, can stay within one count over the run's periods under a mean thrust in
        the band (``STOP_TOL`` of slack).

        The speed ``(p1 - before) / dt`` is the beam's mean over the period that ended at ``p1``:
        its speed at that period's *middle*. The half period from there to ``p1`` brakes (or
        drives) the beam too, under that period's thrust and the next one's (the hull: the rotor
        moves between them, and the drive reaches it ``latency`` late); without it a beam braked
        hard by -24 V and -13 V while it climbed at 11 deg/s read as stopped dead on the nominal
        twin during training (the reference twin run stopped at its 530th step)."""
        p1 = self._run[0][0]
        v = (p1 - self._before) / self.dt  # the mean speed over the period before p1 [rad/s]
        t = (len(self._run) - 1) * self.dt
        g_lo, g_hi = self._gravity_band(p1)
        damp = self._damp * v
        d_lo, d_hi = _hull(damp / self.factor, damp * self.factor)
        a_lo = thrust_lo - g_hi - d_hi - self._allowed
        a_hi = thrust_hi - g_lo - d_lo + self._allowed
        first, second = self._run[0], self._run[1]
        h_lo = min(first[1], second[1]) - g_hi - d_hi - self._allowed  # the half period before p1
        h_hi = max(first[2], second[2]) - g_lo - d_lo + self._allowed
        w = 0.5 * self.dt * t  # its acceleration acts on the speed over the whole run
        lo = v * t + w * h_lo + 0.5 * a_lo * t * t
        hi = v * t + w * h_hi + 0.5 * a_hi * t * t
        return lo - STOP_TOL <= 0.0 <= hi + STOP_TOL

    def _jump_check(self) -> None:
        """The jump test on the last three readings ``x0, x1, x2`` (stamps ``s0, s1, s2``): the
        change of the mean speed ``(x2 - x1) / h2 - (x1 - x0) / h1`` is the beam's acceleration
        integrated over the ``(h1 + h2) / 2`` between the two periods' middles, and that
        acceleration is bounded by the plant: thrust of the two periods' drives (the hull of their
        bands: the rotor is between them, the drive reaches it late), gravity over the readings'
        range, damping over the speeds seen, friction, each allowed plant's. A reading that
        jumps by more (an encoder miscount, a glitch, an offset or a sign flip that appears in one
        period: a 10 deg offset passed every check, 1.75 rad/s being under the rate check's 6) is an
        :class:`ImplausibleReading`; one that stops within one count in one period, faster than any
        such plant brakes, a frozen sensor (:class:`ModelDisagreement`, the stop-dead test's
        one-period twin). Off near the end stop (``JUMP_END_STOP``)."""
        (x0, s0, *_), (x1, s1, lo1, hi1), (x2, s2, lo2, hi2) = self._path
        h1, h2 = s1 - s0, s2 - s1
        if not (h1 > 1e-6 and h2 > 1e-6):
            return  # a clock that did not advance (a fake one): no speeds to compare
        if max(abs(x0), abs(x1), abs(x2)) >= self.end_stop - JUMP_END_STOP:
            return
        f = self.factor
        s_lo, s_hi = math.sin(min(x0, x1, x2)), math.sin(max(x0, x1, x2))  # sin is monotone on the travel
        g_lo = min(self._grav * s_lo / f, self._grav * s_lo * f)
        g_hi = max(self._grav * s_hi / f, self._grav * s_hi * f)
        v1, v2 = (x1 - x0) / h1, (x2 - x1) / h2
        # the speed within the two periods: between the two means, give or take the slack's worth
        v_lo, v_hi = min(v1, v2) - JUMP_TOL / min(h1, h2), max(v1, v2) + JUMP_TOL / min(h1, h2)
        d_lo, d_hi = self._damp * v_lo * (f if v_lo < 0 else 1 / f), self._damp * v_hi * (f if v_hi > 0 else 1 / f)
        a_lo = min(lo1, lo2) - g_hi - d_hi - self._allowed
        a_hi = max(hi1, hi2) - g_lo - d_lo + self._allowed
        mid = 0.5 * (h1 + h2)
        tol = JUMP_TOL * (1.0 / h1 + 1.0 / h2)
        change = v2 - v1
        if a_lo * mid - tol <= change <= a_hi * mid + tol:
            return
        bound = (
            f"where no plant near the model (thrust and gravity each within x{f:g}) changes it by more than "
            f"{math.degrees(a_lo * mid):.0f}..{math.degrees(a_hi * mid):.0f} deg/s (+-{math.degrees(tol):.0f}) under "
            f"the drive"
        )
        if abs(x2 - x1) <= COUNT_RAD * 1.01:  # it stopped within one period: frozen, not a jump
            raise ModelDisagreement(
                f"pitch reading stopped dead at {math.degrees(x2):.2f} deg within one period (after "
                f"{math.degrees(x0):.2f}, {math.degrees(x1):.2f}): its speed changed by {math.degrees(change):.0f} "
                f"deg/s within {mid * 1e3:.0f} ms, {bound}; the sensor is frozen (the drive is blind), or the drive "
                f"does not reach the motors"
            )
        raise ImplausibleReading(
            f"pitch reading jumped to {math.degrees(x2):.2f} deg (from {math.degrees(x1):.2f}, after "
            f"{math.degrees(x0):.2f}): its speed changed by {math.degrees(change):.0f} deg/s within "
            f"{mid * 1e3:.0f} ms, {bound}: an encoder miscount, a glitch or an offset"
        )

    def update(self, pitch: float, voltage: float, stamp: float | None = None) -> None:
        """The reading at the end of a period that applied ``voltage`` [V]; ``stamp``: the host's
        time of the reading [s] (the jump test's intervals; default: one period after the last)."""
        if self.steps <= 0:
            return
        v = float(voltage) if math.isfinite(voltage) else 0.0
        self._rotor, mean_full = self._advance(self._rotor, self._effective(v, self.dead_zone))
        self._rotor_db, mean_db = self._advance(self._rotor_db, self._effective(v, self.dead_zone + self.volts))
        row = (float(pitch), *self._thrust_band(mean_full, mean_db), v)
        if stamp is None:
            stamp = self._path[-1][1] + self.dt if self._path else 0.0
        self._path.append((row[0], float(stamp), row[1], row[2]))
        if len(self._path) == 3:
            self._jump_check()
        if any(abs(pitch - r[0]) > COUNT_RAD * 1.01 for r in self._run):
            self._before = self._run[-1][0]  # a new run of readings at rest begins here
            self._run.clear()
        self._run.append(row)
        n = len(self._run)
        if n == STOP_STEPS + 1 and self._before is not None and not self._at_end_stop(pitch):
            later = list(self._run)[1:]
            if not self._stop_is_possible(sum(r[1] for r in later) / len(later), sum(r[2] for r in later) / len(later)):
                speed = (self._run[0][0] - self._before) / self.dt
                raise ModelDisagreement(
                    f"pitch reading stopped dead at {math.degrees(pitch):.2f} deg (within one count for {STOP_STEPS} "
                    f"periods) right after moving at {math.degrees(speed):.0f} deg/s, under {row[3]:.1f} V: "
                    f"no plant near the model (thrust and gravity each within x{self.factor:g}) stops that fast; "
                    f"the sensor is frozen (the drive is blind), or the drive does not reach the motors"
                )
        if n < self.steps + 1 or self._at_end_stop(pitch):
            return
        # Every window from ``steps`` periods up to the whole run: a short one sees a strong
        # drive at once, a long one a weak drive (the departure grows as the window squared).
        for periods in range(self.steps, n):
            ok, off = self._rest_is_possible(periods)
            if not ok:
                break
        else:
            return
        volts = [r[3] for r in list(self._run)[-periods:]]
        raise ModelDisagreement(
            f"pitch reading {math.degrees(pitch):.2f} deg held within one count for {periods} periods under "
            f"{min(volts):.1f}..{max(volts):.1f} V, where no plant near the model (thrust and gravity each within "
            f"x{self.factor:g}, a {self.volts:g} V dead band, friction) rests: its readings would have curved away by "
            f"at least {math.degrees(off):.1f} deg more; the sensor is frozen (the drive was blind), the zero is "
            f"wrong, or the drive does not reach the motors"
        )
