"""Reading and validating transition logs for identification; cutting them into windows.

A log is a hardware run's ``transitions.csv`` (``aero_jax.hardware.logs.TRANSITION_COLUMNS``:
the excitation's, a training run's or an evaluation's): row ``k`` holds the voltage written at
the start of period ``k`` (``voltage_v`` [V], after the clamp) and the pitch read at its end
(``pitch_rad``). Rows of ``phase = stop`` (the safe stop) end a contiguous stretch, and so does
any gap in ``clock_s`` other than about one period (a pause, a restart: the clock restarts).

Every problem is a :class:`LogError` whose one-line message names the file.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np

REQUIRED_COLUMNS = ("phase", "clock_s", "pitch_rad", "voltage_v")
SG_HALF = 3
"""Half-width of the Savitzky-Golay (order 2) derivative for the initial pitch rate [periods]."""


class LogError(ValueError):
    """A log cannot be used; the message names the file and the problem."""


@dataclasses.dataclass
class Stretch:
    """Contiguous periods of one log: ``pitch [n]`` [rad] and ``voltage [n]`` [V], where
    ``voltage[k]`` drove the period that ended with the reading ``pitch[k]``."""

    source: str
    first_row: int
    """Data row (1 = the first after the header) of element 0."""
    pitch: np.ndarray
    voltage: np.ndarray


@dataclasses.dataclass
class LogData:
    path: Path
    stretches: list
    latency_s: float | None
    """The actuation latency the run recorded (the twin's ``latency_s`` in ``excite.json``),
    None where unknown (the real device)."""
    latency_source: str


def log_files(arg) -> list[Path]:
    """The transition logs named by a command-line argument: a file, or a directory's
    ``transitions.csv`` (``transitions.abandoned.csv``, an abandoned attempt's rows, is not read)."""
    path = Path(arg)
    if path.is_dir():
        f = path / "transitions.csv"
        if not f.is_file():
            if (path / "excite.json").is_file():  # a committed excitation run: its log is git-ignored
                raise LogError(
                    f"{path}: holds the excitation plan (excite.json) but not its transitions.csv (the logs of "
                    f"results/ are not committed): record one, on the twin in about a minute: python -m "
                    f"aero_jax.hardware excite --backend sim --no-realtime --seconds 60 --mismatch thrust_scale=0.8 "
                    f"Dm=1.3 --out runs/excite, then identify runs/excite (docs/hardware.md)"
                )
            raise LogError(f"{path}: no transitions.csv in this directory (give a run directory or a log file)")
        return [f]
    if not path.is_file():
        raise LogError(f"{path}: no such file or directory")
    return [path]


def _latency(path: Path):
    plan = path.parent / "excite.json"
    if not plan.is_file():
        return None, "unknown (no excite.json beside the log)"
    try:
        sessions = json.loads(plan.read_text()).get("sessions", [])
        values = {s["backend"].get("latency_s") for s in sessions}
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise LogError(f"{plan}: not a readable excitation plan ({type(err).__name__})") from None
    values.discard(None)
    if len(values) == 1:
        return float(values.pop()), f"{plan} (the twin's latency_s)"
    if len(values) > 1:
        raise LogError(f"{plan}: the sessions ran with different latencies {sorted(values)}; identify them apart")
    return None, f"unknown ({plan} names no latency: a real device)"


def _number(path, row, col, text):
    if text is None or text.strip() == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise LogError(f"{path}: row {row}: {col} = {text!r} is not a number") from None


def read_log(path, dt: float = 0.1, min_periods: int = 60) -> LogData:
    """Read and check one transition log (see the module docstring). ``min_periods``: the
    shortest usable contiguous stretch (one window with its lead-in)."""
    path = Path(path)
    out = _stretches(path, _read_rows(path), dt)
    _check_usable(path, out, dt, min_periods)
    latency, source = _latency(path)
    return LogData(path=path, stretches=out, latency_s=latency, latency_source=source)


def _read_rows(path: Path) -> list[dict]:
    """The log's rows as dicts; LogError if it is not CSV or lacks a required column."""
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            header = reader.fieldnames
            rows = list(reader) if header else []
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise LogError(f"{path}: cannot read as CSV ({type(err).__name__}: {err})") from None
    if not header:
        raise LogError(f"{path}: empty file (no header row)")
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise LogError(
            f"{path}: missing column(s) {', '.join(missing)}; a transition log has "
            f"{', '.join(REQUIRED_COLUMNS)} (python -m aero_jax.hardware writes them)"
        )
    return rows


def _stretches(path: Path, rows: list[dict], dt: float) -> list[Stretch]:
    """The contiguous stretches of ``rows``: cut at the safe stop's rows and at clock gaps other
    than about one period; LogError for a NaN or blank value."""
    stretches, current, start = [], [], 1
    prev_clock = None
    bad = []
    for i, r in enumerate(rows, start=1):
        if r["phase"] == "stop":  # the safe stop's row: not a period
            if current:
                stretches.append((start, current))
            current, prev_clock = [], None
            continue
        clock = _number(path, i, "clock_s", r["clock_s"])
        pitch = _number(path, i, "pitch_rad", r["pitch_rad"])
        volt = _number(path, i, "voltage_v", r["voltage_v"])
        for col, v in (("pitch_rad", pitch), ("voltage_v", volt), ("clock_s", clock)):
            if not math.isfinite(v):
                bad.append((i, col))
        if bad:
            continue
        if prev_clock is not None and not (0.5 * dt <= clock - prev_clock <= 1.5 * dt):
            stretches.append((start, current))
            current = []
        if not current:
            start = i
        current.append((pitch, volt))
        prev_clock = clock
    if bad:
        i, col = bad[0]
        raise LogError(
            f"{path}: row {i}: {col} is NaN or blank ({len(bad)} such value(s) in the log): "
            f"a damaged log; remove those rows or rerun the experiment"
        )
    if current:
        stretches.append((start, current))
    return [Stretch(str(path), s, np.array([p for p, _ in c]), np.array([v for _, v in c])) for s, c in stretches if c]


def _check_usable(path: Path, out: list[Stretch], dt: float, min_periods: int) -> None:
    """LogError if no stretch is long enough, or the voltage does not excite the plant (all 0 V,
    or saturated)."""
    longest = max((len(s.pitch) for s in out), default=0)
    if longest < min_periods:
        raise LogError(
            f"{path}: too short: the longest contiguous stretch is {longest} periods "
            f"({longest * dt:.1f} s); identification needs at least {min_periods} "
            f"({min_periods * dt:.1f} s)"
        )
    volts = np.concatenate([s.voltage for s in out])
    vmax = float(np.max(np.abs(volts)))
    if vmax == 0.0:
        raise LogError(f"{path}: the voltage is 0 V throughout: nothing excites the plant")
    driven = volts[volts != 0.0]
    saturated = float(np.mean(np.abs(driven) >= 0.98 * vmax))
    if saturated > 0.9:
        raise LogError(
            f"{path}: the voltage is saturated at +-{vmax:.3g} V in {100 * saturated:.0f}% of the "
            f"driven periods: the response cannot be told from the limit; rerun the excitation "
            f"with a smaller --prbs-v or a larger --max-voltage"
        )


@dataclasses.dataclass
class Windows:
    """``n`` windows of ``W`` periods with a rotor lead-in of ``L`` periods (numpy, float32).

    For a window starting at reading ``s`` of a stretch: ``u [n, L+W+1]`` = voltages of periods
    ``s-L .. s+W`` (``u[:, 0]`` is only the voltage still in effect during the first period's
    latency), ``y [n, W+1]`` = readings ``s .. s+W`` [rad], ``theta_lead [n]`` = reading ``s-L``,
    ``rate0 [n]`` = the smoothed pitch rate at ``s`` [rad/s], ``rate [n, W+1]`` the same along
    the window (for one-step predictions)."""

    u: np.ndarray
    y: np.ndarray
    theta_lead: np.ndarray
    rate: np.ndarray
    source: list
    row: np.ndarray
    lead: int
    length: int

    @property
    def n(self) -> int:
        return len(self.y)

    @property
    def rate0(self) -> np.ndarray:
        return self.rate[:, 0]

    def take(self, idx) -> "Windows":
        idx = np.asarray(idx, int)
        return Windows(
            self.u[idx],
            self.y[idx],
            self.theta_lead[idx],
            self.rate[idx],
            [self.source[i] for i in idx],
            self.row[idx],
            self.lead,
            self.length,
        )


def sg_rate(pitch: np.ndarray, dt: float) -> np.ndarray:
    """Savitzky-Golay (order 2, 2*SG_HALF+1 points) derivative of ``pitch [n]`` [rad/s]; the
    edges use ``np.gradient``. It averages the encoder's 0.125 deg steps over 0.7 s."""
    h = SG_HALF
    k = np.arange(-h, h + 1, dtype=float)
    coef = k / (np.sum(k * k) * dt)
    rate = np.gradient(pitch, dt)
    if len(pitch) > 2 * h:
        rate[h:-h] = np.correlate(pitch, coef, mode="valid")
    return rate


def make_windows(stretches, length: int, lead: int, dt: float, end_stop: float) -> Windows:
    """Non-overlapping windows of ``length`` periods, each with ``lead`` periods before it in
    the same stretch. Windows that touch the end stop (within 1 deg) are left out: the stop
    is not what is identified."""
    u, y, th, rate, src, row = [], [], [], [], [], []
    margin = end_stop - math.radians(1.0)
    for s in stretches:
        r = sg_rate(s.pitch, dt)
        n = len(s.pitch)
        for start in range(lead, n - length - SG_HALF, length):
            yy = s.pitch[start : start + length + 1]
            if np.max(np.abs(yy)) >= margin:
                continue
            u.append(s.voltage[start - lead : start + length + 1])
            y.append(yy)
            th.append(s.pitch[start - lead])
            rate.append(r[start : start + length + 1])
            src.append(s.source)
            row.append(s.first_row + start)
    f32 = lambda a: np.asarray(a, np.float32).reshape(len(a), -1) if a else np.zeros((0, 0), np.float32)  # noqa
    return Windows(f32(u), f32(y), np.asarray(th, np.float32), f32(rate), src, np.asarray(row, int), lead, length)
