"""A study's logs while it trains: ``progress.csv`` and TensorBoard event files.

After every chunk the runner hands the host metrics of the iterations it just trained to
:meth:`LiveLog.append`; every run (arm, seed) and iteration becomes one row of
``DIR/progress.csv`` and one TensorBoard step under ``DIR/tb/ARM/seed_K/`` with the scalars SB3's
logger reports (:data:`SCALARS`; the step is the run's env steps at the end of the iteration), so
``tensorboard --logdir DIR/tb`` shows every arm and seed while the study runs.

The logs are derived from the checkpointed metrics, never the other way round: a resume calls
:meth:`LiveLog.rebuild` with the restored buffers, which rewrites both logs up to the checkpoint
(a kill between a checkpoint and its log rows, or halfway through them, leaves neither a gap nor
a repeated step). The compiled core knows nothing of this; the TensorBoard writer is tensorboardX,
imported when the first events are written.
"""

from __future__ import annotations

import csv
import io
import math
import shutil
from pathlib import Path

import numpy as np

from aero_jax.store import files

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
appear only at the iterations that evaluated; ``time/fps`` (env steps per second of one run, from
the chunk's wall time) is added to every row."""
COLUMNS = ["arm", "seed", "iteration", "env_steps", *SCALARS, "time/fps"]


class LiveLog:
    """The logs of one sweep output directory ``out`` (process 0 writes them).

    ``arms``/``seeds`` name the runs of the arm-major run axis, ``n_steps`` is the env steps per
    iteration of one run. ``tensorboard=False`` writes the CSV only.
    """

    def __init__(self, out, arms: list[str], seeds: int, n_steps: int, tensorboard: bool = True):
        self.out, self.arms, self.seeds, self.n_steps = Path(out), list(arms), seeds, n_steps
        self.tensorboard = tensorboard
        self._writers: dict = {}

    # ---- rows ---------------------------------------------------------------------------

    def _rows(self, metrics, runs: range, lo: int, hi: int, fps: float):
        """``(run, iteration, {column: value})`` of runs ``runs`` and iterations ``[lo, hi)``,
        iteration by iteration (so that a rebuild writes the rows in the order the chunks did)."""
        fields = {tag: np.asarray(getattr(metrics, name)) for tag, name in SCALARS.items()}
        evaluated = np.asarray(metrics.eval_step) >= 0
        for it in range(lo, hi):
            for r in runs:
                values = {}
                for tag, x in fields.items():
                    v = float(x[r, it])
                    if tag == "train/entropy_loss":
                        v = -v
                    if tag.startswith("eval/") and not evaluated[r, it]:
                        v = math.nan
                    values[tag] = v
                values["time/fps"] = fps
                yield r, it, values

    def _csv_text(self, rows, header: bool) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        if header:
            w.writerow(COLUMNS)
        for r, it, values in rows:
            w.writerow([self.arms[r // self.seeds], r % self.seeds, it, (it + 1) * self.n_steps,
                        *(_cell(values[c]) for c in COLUMNS[4:])])
        return buf.getvalue()

    # ---- writing ------------------------------------------------------------------------

    def append(self, metrics, runs: range, lo: int, hi: int, chunk_s: float) -> None:
        """Log iterations ``[lo, hi)`` of runs ``runs`` (host metrics ``[R, iterations]``, the run
        axis padded or not), trained in ``chunk_s`` seconds."""
        fps = (hi - lo) * self.n_steps / chunk_s if chunk_s > 0 else math.nan
        rows = list(self._rows(metrics, runs, lo, hi, fps))
        path = self.out / PROGRESS
        text = self._csv_text(rows, header=not path.exists())
        with open(path, "a", newline="") as fh:  # appended, then flushed: a reader sees whole rows
            fh.write(text)
            fh.flush()
        if self.tensorboard:
            self._events(rows)

    def rebuild(self, metrics, done: list[tuple[range, int]], chunk_s: list[float]) -> None:
        """Rewrite both logs from restored metrics: ``done`` lists ``(runs, iterations done)`` per
        group; ``chunk_s`` the wall times recorded with the checkpoint (the fps of those rows is
        their group's mean, as the per-chunk split of an earlier session is not kept)."""
        shutil.rmtree(self.out / TB_DIR, ignore_errors=True)
        self.close()
        fps = self.n_steps / float(np.mean(chunk_s)) if chunk_s else math.nan
        rows = [row for runs, it in done for row in self._rows(metrics, runs, 0, it, fps)]
        files.atomic_write_text(self.out / PROGRESS, self._csv_text(rows, header=True))
        if self.tensorboard and rows:
            self._events(rows)

    def _events(self, rows) -> None:
        """One TensorBoard step per row, in its run's directory ``tb/ARM/seed_K``."""
        for r, it, values in rows:
            writer = self._writer(r)
            step = (it + 1) * self.n_steps
            for tag, v in values.items():
                if not math.isnan(v):
                    writer.add_scalar(tag, v, step)
        for writer in self._writers.values():
            writer.flush()

    def _writer(self, r: int):
        if r not in self._writers:
            from tensorboardX import SummaryWriter  # imported when events are written: a light, optional import

            logdir = self.out / TB_DIR / _safe(self.arms[r // self.seeds]) / f"seed_{r % self.seeds}"
            self._writers[r] = SummaryWriter(logdir=str(logdir), flush_secs=3600)
        return self._writers[r]

    def close(self) -> None:
        for writer in self._writers.values():
            writer.close()
        self._writers = {}


def _cell(v: float) -> str:
    return "" if math.isnan(v) else repr(float(np.float32(v)))


def _safe(name: str) -> str:
    """An arm name as a directory name (``|`` and ``,`` are fine on POSIX; ``/`` is not)."""
    return name.replace("/", "_").replace("\\", "_")


def read_progress(out) -> dict:
    """``progress.csv`` of a running or interrupted study as ``{(arm, seed): {column: [values]}}``
    (rows in the order written; empty cells are NaN)."""
    path = Path(out) / PROGRESS
    runs: dict = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            key = (row["arm"], int(row["seed"]))
            run = runs.setdefault(key, {c: [] for c in COLUMNS[2:]})
            for c in COLUMNS[2:]:
                run[c].append(float(row[c]) if row[c] != "" else math.nan)
    return runs
