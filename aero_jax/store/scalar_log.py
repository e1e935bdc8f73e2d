"""Live logs of scalars: ``progress.csv`` rows and TensorBoard event files, SB3's tag names.

A :class:`ScalarLog` writes rows of ``{tag: value}`` per run and step to ``DIR/progress.csv``
(one CSV, the run's key columns first) and to TensorBoard events under ``DIR/tb/<run dir>/``
(tensorboardX, imported when the first events are written), so that ``tensorboard --logdir
DIR/tb`` shows the runs while they train. A NaN value is an empty CSV cell and no event.

The logs are derived from a record kept elsewhere (a checkpoint's metrics), never the other way
round: :meth:`ScalarLog.rebuild` rewrites both from the rows of that record (a resume after a kill
between the record and its log rows, or halfway through them, leaves neither a gap nor a repeated
step); :meth:`ScalarLog.append` adds the rows of what was trained since.

:data:`SCALARS` is the naming both the study (:mod:`aero_jax.sweep.live_log`) and the device
(:mod:`aero_jax.hardware.train`) use: SB3's logger tags for the fields of
:class:`aero_jax.learner.ppo.IterationMetrics` (:func:`sb3_values` applies SB3's conventions).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import shutil
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from aero_jax.store import file_names, files

PROGRESS = "progress.csv"
TB_DIR = "tb"
SCALARS = {
    "eval/mean_deviation_deg": "eval_deviation",
    "eval/mean_abs_voltage": "eval_voltage",
    "train/policy_gradient_loss": "policy_loss",
    "train/value_loss": "value_loss",
    "train/entropy_loss": "entropy",  # SB3 logs minus the entropy
    "train/approx_kl": "approx_kl",
    "train/clip_fraction": "clip_fraction",
    "rollout/reward_per_step": "rollout_reward",
    "rollout/mean_abs_voltage": "rollout_voltage",
    "rollout/episodes": "episodes",
}
"""TensorBoard tag -> :class:`aero_jax.learner.ppo.IterationMetrics` field. The evaluation tags
appear only at the iterations that evaluated; ``time/fps`` (:data:`FPS`, env steps per second of
one run) follows them in a row."""
FPS = "time/fps"


def sb3_values(fields: Mapping[str, float], evaluated: bool) -> dict[str, float]:
    """``{tag: value}`` of :data:`SCALARS` from one iteration's ``{field: value}``: SB3's sign of
    the entropy loss, NaN for the evaluation tags of an iteration that did not evaluate (and for a
    missing or None field)."""
    values = {}
    for tag, name in SCALARS.items():
        v = fields.get(name)
        v = math.nan if v is None else float(v)
        if tag == "train/entropy_loss":
            v = -v
        if tag.startswith("eval/") and not evaluated:
            v = math.nan
        values[tag] = v
    return values


@dataclasses.dataclass(frozen=True)
class Row:
    """One step of one run: ``keys`` (the CSV's key columns, in order), ``run`` (the run's
    TensorBoard directory under ``tb/``, ``()`` for ``tb/`` itself), ``step`` (the TensorBoard
    step) and ``values`` (``{tag: float}``, NaN: none)."""

    keys: tuple
    run: tuple[str, ...]
    step: int
    values: Mapping[str, float]


class ScalarLog:
    """``DIR/progress.csv`` with columns ``key_columns + tags`` and ``DIR/tb/<run>/`` events.

    ``tensorboard=False`` writes the CSV only.
    """

    def __init__(self, out, key_columns: list[str], tags: list[str], tensorboard: bool = True):
        self.out = Path(out)
        self.key_columns, self.tags = list(key_columns), list(tags)
        self.tensorboard = tensorboard
        self._writers: dict = {}

    @property
    def columns(self) -> list[str]:
        return [*self.key_columns, *self.tags]

    def _csv_text(self, rows: list[Row], header: bool) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        if header:
            w.writerow(self.columns)
        for row in rows:
            w.writerow([*row.keys, *(cell(row.values.get(t, math.nan)) for t in self.tags)])
        return buf.getvalue()

    def append(self, rows: Iterable[Row]) -> None:
        """Add ``rows`` to both logs (the CSV appended and flushed: a reader sees whole rows)."""
        rows = list(rows)
        path = self.out / PROGRESS
        text = self._csv_text(rows, header=not path.exists())
        with open(path, "a", newline="") as fh:
            fh.write(text)
            fh.flush()
        if self.tensorboard:
            self._events(rows)

    def rebuild(self, rows: Iterable[Row]) -> None:
        """Rewrite both logs as ``rows`` (the record so far; none: empty logs)."""
        rows = list(rows)
        self.close()
        shutil.rmtree(self.out / TB_DIR, ignore_errors=True)
        files.atomic_write_text(self.out / PROGRESS, self._csv_text(rows, header=True))
        if self.tensorboard and rows:
            self._events(rows)

    def _events(self, rows: list[Row]) -> None:
        for row in rows:
            writer = self._writer(row.run)
            for tag in self.tags:
                v = row.values.get(tag, math.nan)
                if not math.isnan(v):
                    writer.add_scalar(tag, v, row.step)
        for writer in self._writers.values():
            writer.flush()

    def _writer(self, run: tuple[str, ...]):
        if run not in self._writers:
            from tensorboardX import SummaryWriter  # imported when events are written

            logdir = self.out / TB_DIR
            for part in run:
                logdir = logdir / safe_dir_name(part)
            self._writers[run] = SummaryWriter(logdir=str(logdir), flush_secs=3600)
        return self._writers[run]

    def close(self) -> None:
        for writer in self._writers.values():
            writer.close()
        self._writers = {}


def cell(v: float) -> str:
    """A CSV cell: empty for NaN, else the float32 value's shortest repr (what TensorBoard keeps)."""
    v = float(v)
    return "" if math.isnan(v) else repr(float(np.float32(v)))


def safe_dir_name(name: str) -> str:
    """A run's name as a directory name: :func:`aero_jax.store.file_names.file_name`, the one rule
    (injective: arms ``x/y`` and ``x_y`` get ``x%2Fy`` and ``x_y``; ``..`` is ``%2E.``)."""
    return file_names.file_name(name)


def read_rows(out, key_columns: list[str], columns: list[str]) -> dict:
    """``DIR/progress.csv`` as ``{(key values as str...): {column: [floats]}}`` of ``columns``
    (rows in the order written; empty cells are NaN)."""
    runs: dict = {}
    with open(Path(out) / PROGRESS, newline="") as fh:
        for row in csv.DictReader(fh):
            key = tuple(row[k] for k in key_columns)
            run = runs.setdefault(key, {c: [] for c in columns})
            for c in columns:
                run[c].append(float(row[c]) if row[c] != "" else math.nan)
    return runs
