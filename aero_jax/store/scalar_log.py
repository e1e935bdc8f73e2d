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
The study adds SB3's ``time/total_timesteps``, ``train/learning_rate``, ``eval/mean_reward`` and
``eval/mean_ep_length`` with SB3's meaning (:func:`sb3_derived`), SB3's ``time/fps``
(:func:`sb3_fps`) and the values its compiled loop records for SB3's ``rollout/ep_rew_mean``,
``rollout/ep_len_mean``, ``train/loss``, ``train/explained_variance`` and ``train/std``
(:data:`SB3_LOGGED`), so that an SB3 run and a study's run overlay in one TensorBoard. The
Aero-specific tags (``eval/mean_deviation_deg``, ``rollout/reward_per_step``, ...) stay beside them.
One difference of timing: SB3 dumps an update's ``train/*`` with the next rollout's step (its
learn loop logs before it trains); here they carry their own iteration's step.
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
TOTAL_TIMESTEPS = "time/total_timesteps"
LEARNING_RATE = "train/learning_rate"
EVAL_REWARD = "eval/mean_reward"
EVAL_LENGTH = "eval/mean_ep_length"
SB3_DERIVED = (TOTAL_TIMESTEPS, LEARNING_RATE, EVAL_REWARD, EVAL_LENGTH)
"""SB3's tags that the study derives from its record (:func:`sb3_derived`), beside :data:`SCALARS`
and :data:`FPS`."""
SB3_LOGGED = {
    "rollout/ep_rew_mean": "ep_rew_mean",
    "rollout/ep_len_mean": "ep_len_mean",
    "train/loss": "loss",
    "train/explained_variance": "explained_variance",
    "train/std": "std",
}
"""SB3's tags of values the study's compiled loop records with SB3's meaning -> their
:class:`aero_jax.learner.ppo.IterationMetrics` field: ``rollout/ep_rew_mean`` and
``rollout/ep_len_mean`` the mean return and length of the run's last 100 completed training
episodes (SB3's ``ep_info_buffer`` as Monitor fills it: the environment's reward, an episode
completed by termination or truncation; none while no episode has completed, as SB3 logs none),
``train/loss`` the total loss of the update's last minibatch, ``train/explained_variance`` the
rollout's values against its GAE returns (NaN, no event, when the returns do not vary),
``train/std`` ``mean(exp(log_std))`` after the update. A study resumed from a checkpoint of an
aero_jax before them has none for the iterations trained before, and its episode window starts
empty then (:data:`aero_jax.sweep.runner.CHECKPOINT_LAYOUT`)."""


def sb3_fps(steps: int, seconds: float) -> float:
    """SB3's ``time/fps``: ``int(env steps since the start / seconds since the start)`` (one run's
    steps; ``OnPolicyAlgorithm.dump_logs``); NaN before any time has passed."""
    return float(int(steps / seconds)) if seconds > 0 else math.nan


def sb3_derived(
    steps: int, learning_rate: float, eval_deviation_deg: float, evaluated: bool, crashed: bool, eval_steps: int
) -> dict[str, float]:
    """SB3's tags of one iteration of one run, from the study's record:

    * ``time/total_timesteps``: the run's env steps after the iteration's rollout (``steps``).
    * ``train/learning_rate``: the run's (constant) learning rate.
    * ``eval/mean_reward``, ``eval/mean_ep_length`` (EvalCallback's ``evaluate_policy`` on the
      evaluation environment, deterministic; its episodes are all alike): the evaluation runs the
      Baseline's task without action penalty for ``eval_steps`` steps, whose reward is ``-|theta -
      r|`` [rad] per step, so the episode's return is ``-eval_steps x`` the mean deviation [rad] and
      its length ``eval_steps``. A crashed evaluation (the pitch limit reached: SB3's episode ends
      there, with the termination's scaled reward) is NaN, as an iteration without evaluation.
    """
    values = {
        TOTAL_TIMESTEPS: float(steps),
        LEARNING_RATE: float(learning_rate),
        EVAL_REWARD: math.nan,
        EVAL_LENGTH: math.nan,
    }
    if evaluated and not crashed:
        values[EVAL_REWARD] = -eval_steps * math.radians(float(eval_deviation_deg))
        values[EVAL_LENGTH] = float(eval_steps)
    return values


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


def sb3_logged(fields: Mapping[str, float]) -> dict[str, float]:
    """``{tag: value}`` of :data:`SB3_LOGGED` from one iteration's ``{field: value}`` (NaN for a
    missing or None field: metrics of an older record)."""
    values = {}
    for tag, name in SB3_LOGGED.items():
        v = fields.get(name)
        values[tag] = math.nan if v is None else float(v)
    return values


@dataclasses.dataclass(frozen=True)
class Row:
    """One step of one run: ``keys`` (the CSV's key columns, in order), ``run`` (the run's
    TensorBoard directory under ``tb/``, ``()`` for ``tb/`` itself), ``step`` (the TensorBoard
    step), ``values`` (``{tag: float}``, NaN: none) and ``tag_steps`` (``{tag: step}`` for tags
    whose TensorBoard step is another: SB3's EvalCallback logs at the evaluation's step)."""

    keys: tuple
    run: tuple[str, ...]
    step: int
    values: Mapping[str, float]
    tag_steps: Mapping[str, int] = dataclasses.field(default_factory=dict)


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
                    writer.add_scalar(tag, v, row.tag_steps.get(tag, row.step))
        for writer in self._writers.values():
            writer.flush()

    def _writer(self, run: tuple[str, ...]):
        if run not in self._writers:
            from tensorboardX import SummaryWriter  # imported when events are written

            logdir = self.out / TB_DIR
            for part in run:
                logdir = logdir / _safe_dir_name(part)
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


def _safe_dir_name(name: str) -> str:
    """A run's name as a directory name: :func:`aero_jax.store.file_names.file_name`, the one rule
    (injective: arms ``x/y`` and ``x_y`` get ``x%2Fy`` and ``x_y``; ``..`` is ``%2E.``)."""
    return file_names.file_name(name)


def read_rows(out, key_columns: list[str], columns: list[str]) -> dict:
    """``DIR/progress.csv`` as ``{(key values as str...): {column: [floats]}}`` of ``columns``
    (rows in the order written; empty cells are NaN, and so are the columns of a log written
    before they existed: an older aero_jax's study stays readable)."""
    runs: dict = {}
    with open(Path(out) / PROGRESS, newline="") as fh:
        for row in csv.DictReader(fh):
            key = tuple(row[k] for k in key_columns)
            run = runs.setdefault(key, {c: [] for c in columns})
            for c in columns:
                v = row.get(c)
                run[c].append(float(v) if v not in (None, "") else math.nan)
    return runs
