"""Logs that survive a crash: every transition and every event is on disk as it happens.

* :class:`TransitionLog`: one CSV row per control period (training, evaluation, settling),
  opened line-buffered in append mode, so each row reaches the operating system when its
  newline is written: a crash of the process (an exception, Ctrl-C, a kill) loses nothing
  already stepped. ``fsync`` (which also survives a power cut) runs at the end of each rollout,
  each evaluation and at close, not every step: on a laptop disk it costs milliseconds.
* :class:`EventLog`: one JSON object per line (start-up, overruns, safety stops, each step of
  the shutdown sequence with its reason), mirrored to the ``logging`` module as one line
  ``EVENT key=value ...`` (:func:`format_event`: the format of every device command; ``check``,
  which keeps no files, has an event log without a file).
* :class:`DiskFull`: fault injection, both logs failing with ENOSPC from a given row on.
* :func:`set_aside_after`: on a resume, the rows written after the last checkpoint (the
  abandoned rollout, its evaluation and its safe stop) move from ``transitions.csv`` to
  ``transitions.abandoned.csv``, so that ``transitions.csv`` holds exactly the run the
  checkpoint continues, each training step once.
"""

from __future__ import annotations

import csv
import datetime
import errno
import json
import logging
import math
import os
from pathlib import Path

log = logging.getLogger("aero_jax.hardware")

TRANSITION_COLUMNS = (
    "phase",
    "iteration",
    "step",
    "ep_step",
    "clock_s",
    "pitch_rad",
    "target_rad",
    "action",
    "voltage_v",
    "reward",
    "terminated",
    "truncated",
    "safety_stop",
    "late_ms",
    "compute_ms",
)
"""Columns of the transition log. ``phase``: train, eval, settle, hold, or stop (one row after
each safe stop: the final 0 V write, ``voltage_v`` 0, blank if that write failed, with the last
reading). ``step``: the global
training step for train rows (the step the transition counts as), else the phase's own index.
``action``: the policy's unclipped action (action units); ``voltage_v``: what was written to the
motors after the Box clip and the safety clamp [V]. ``late_ms`` < 0: the period's work ended
that long before its deadline; ``compute_ms``: read-to-write time of the host [ms]."""


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, str):
        return v
    if isinstance(v, (bool,)) or type(v).__name__ == "bool_":
        return "1" if v else "0"
    if isinstance(v, (int,)) or type(v).__name__.startswith("int"):
        return str(int(v))
    v = float(v)
    return "nan" if math.isnan(v) else f"{v:.7g}"


ABANDONED_SUFFIX = ".abandoned.csv"


class DiskFull:
    """Fault injection: once the transition log has written ``after_rows`` rows (this
    session), every write to a log sharing this object raises ``OSError(ENOSPC)``."""

    def __init__(self, after_rows: int):
        self.after_rows = int(after_rows)
        self.active = False

    def check(self, path) -> None:
        if self.active:
            raise OSError(errno.ENOSPC, "No space left on device (injected)", str(path))


class TransitionLog:
    """Append-only CSV of transitions (see ``TRANSITION_COLUMNS``); ``fault``: a
    :class:`DiskFull` to inject a full disk."""

    def __init__(self, path, fault: DiskFull | None = None):
        self.fault = fault
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if _torn_tail(self.path):
            # A row cut by a kill (a full disk): appending would glue the next row onto it.
            data = self.path.read_bytes()
            set_aside_after(self.path, data.rfind(b"\n") + 1)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._fh = open(self.path, "a", buffering=1, newline="")  # line-buffered: a row per write
        if new:
            self._fh.write(",".join(TRANSITION_COLUMNS) + "\n")
        self.rows = 0

    def write(self, **row) -> None:
        if self.fault is not None:
            self.fault.active = self.fault.active or self.rows >= self.fault.after_rows
            self.fault.check(self.path)
        self._fh.write(",".join(_fmt(row.get(c)) for c in TRANSITION_COLUMNS) + "\n")
        self.rows += 1

    def tell(self) -> int:
        """Bytes in the file after the rows written so far (a checkpoint records it)."""
        self._fh.flush()
        return self._fh.tell()

    def sync(self) -> None:
        """Flush and fsync (end of a rollout or an evaluation)."""
        if self.fault is not None:
            self.fault.check(self.path)
        if not self._fh.closed:
            self._fh.flush()
            os.fsync(self._fh.fileno())

    def close(self) -> None:
        if not self._fh.closed:
            try:
                self.sync()
            finally:
                self._fh.close()


def format_event(event: str, fields: dict) -> str:
    """The ``logging`` line of an event: ``EVENT key=value ...``, a string value holding a space,
    a quote or an ``=`` (or empty) in JSON quotes, so that the fields read back unambiguously."""
    parts = [event]
    for k, v in fields.items():
        if isinstance(v, str) and (not v or any(c.isspace() or c in "='\"" for c in v)):
            v = json.dumps(v)
        parts.append(f"{k}={v}")
    return " ".join(parts)


def _torn_tail(path: Path) -> bool:
    """Whether ``path`` exists and its last line lacks its newline."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            if fh.tell() == 0:
                return False
            fh.seek(-1, os.SEEK_END)
            return fh.read(1) != b"\n"
    except OSError:
        return False


class EventLog:
    """Append-only JSON lines of events, each flushed as written; ``clock`` gives sim time.
    ``path=None``: no file, only the ``logging`` lines (``check``)."""

    def __init__(self, path, clock=None, fault: DiskFull | None = None):
        self.fault = fault
        self.path = None if path is None else Path(path)
        self._fh = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            torn = _torn_tail(self.path)
            self._fh = open(self.path, "a", buffering=1)
            if torn:  # a killed write (a full disk) left half a line: end it, so the next line is whole JSON
                self._fh.write("\n")
        self.clock = clock
        self.counts: dict[str, int] = {}

    def __call__(self, event: str, level: int = logging.INFO, **fields) -> None:
        self.counts[event] = self.counts.get(event, 0) + 1
        rec = {"time": datetime.datetime.now().isoformat(timespec="milliseconds"), "event": event}
        if self.clock is not None:
            rec["clock_s"] = round(self.clock.now(), 6)
        rec.update(fields)
        if self.fault is not None:
            self.fault.check(self.path)
        if self._fh is not None and not self._fh.closed:
            self._fh.write(json.dumps(rec, default=str) + "\n")
        if log.isEnabledFor(level):
            log.log(level, "%s", format_event(event, fields))

    def close(self) -> None:
        if self._fh is not None and not self._fh.closed:
            try:
                self._fh.flush()
                os.fsync(self._fh.fileno())
            finally:
                self._fh.close()


def close_quietly(*logs) -> None:
    """Close each log, each attempted; a failure (a full disk) goes to ``logging``, not up: at
    the end of a run it would hide the error that ended it."""
    for lg in logs:
        if lg is None:
            continue
        try:
            lg.close()
        except BaseException as err:  # noqa: BLE001
            log.error("closing %s failed: %r", getattr(lg, "path", lg), err)


def set_aside_after(path, keep_bytes: int) -> int:
    """Move everything after the first ``keep_bytes`` bytes of the transition log at ``path``
    to ``<stem>.abandoned.csv`` (appended, under its own header); returns the rows moved.

    ``keep_bytes``: the size the checkpoint recorded (0: no checkpoint, everything goes). The
    rows of an abandoned attempt are those written after the checkpoint a resume continues."""
    path = Path(path)
    if not path.is_file() or path.stat().st_size <= keep_bytes:
        return 0
    data = path.read_bytes()
    header = (",".join(TRANSITION_COLUMNS) + "\n").encode()
    keep = int(keep_bytes) if int(keep_bytes) >= len(header) else 0  # 0: nothing kept
    tail = data[keep:]
    if keep == 0 and tail.startswith(header):
        tail = tail[len(header) :]
    if not tail.strip():
        return 0
    if not tail.endswith(b"\n"):
        tail += b"\n"  # a row cut by a crash: keep it, complete the line
    aside = path.with_name(path.stem + ABANDONED_SUFFIX)
    new = not aside.is_file() or aside.stat().st_size == 0
    with open(aside, "ab") as fh:
        fh.write((header if new else b"") + tail)
        fh.flush()
        os.fsync(fh.fileno())
    with open(path, "r+b") as fh:
        fh.truncate(keep)
        fh.flush()
        os.fsync(fh.fileno())
    return tail.count(b"\n")


def read_transitions(path) -> dict[str, list[str]]:
    """The transition log as ``{column: [values as str]}`` (for tests and plots)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {c: [r[c] for r in rows] for c in TRANSITION_COLUMNS}


def _json_or_none(line: str):
    """A line's record, or None for a blank line or one torn by a killed write."""
    try:
        return json.loads(line) if line.strip() else None
    except json.JSONDecodeError:
        return None


def read_events(path) -> list[dict]:
    with open(path) as fh:
        return [rec for rec in map(_json_or_none, fh) if rec is not None]
