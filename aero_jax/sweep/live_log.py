"""A study's logs while it trains: ``progress.csv`` and TensorBoard event files.

After every chunk the runner hands the host metrics of the iterations it just trained to
:meth:`LiveLog.append`; every run (arm, seed) and iteration becomes one row of
``DIR/progress.csv`` and one TensorBoard step under ``DIR/tb/ARM/seed_K/`` with the scalars SB3's
logger reports (:data:`SCALARS`; the step is the run's env steps at the end of the iteration), so
``tensorboard --logdir DIR/tb`` shows every arm and seed while the study runs.

The logs are derived from the checkpointed metrics, never the other way round: a resume calls
:meth:`LiveLog.rebuild` with the restored buffers, which rewrites both logs up to the checkpoint
(a kill between a checkpoint and its log rows, or halfway through them, leaves neither a gap nor
a repeated step). The compiled core knows nothing of this. The writer (CSV and tensorboardX) and
the naming are :mod:`aero_jax.store.scalar_log`'s, shared with ``python -m aero_jax.hardware
train``; this module turns the sweep's metric buffers ``[runs, iterations]`` into its rows.
"""

from __future__ import annotations

import math

import numpy as np

from aero_jax.store import scalar_log
from aero_jax.store.scalar_log import FPS, PROGRESS, SCALARS, TB_DIR, Row, ScalarLog  # noqa: F401 - re-exported

KEYS = ["arm", "seed", "iteration", "env_steps"]
COLUMNS = [*KEYS, *SCALARS, FPS]


class LiveLog:
    """The logs of one sweep output directory ``out`` (process 0 writes them).

    ``arms``/``seeds`` name the runs of the arm-major run axis, ``n_steps`` is the env steps per
    iteration of one run. ``tensorboard=False`` writes the CSV only.
    """

    def __init__(self, out, arms: list[str], seeds: int, n_steps: int, tensorboard: bool = True):
        self.arms, self.seeds, self.n_steps = list(arms), seeds, n_steps
        self._log = ScalarLog(out, KEYS, [*SCALARS, FPS], tensorboard=tensorboard)

    @property
    def out(self):
        return self._log.out

    @property
    def tensorboard(self) -> bool:
        return self._log.tensorboard

    def _rows(self, metrics, runs: range, lo: int, hi: int, fps: float):
        """The rows of runs ``runs`` and iterations ``[lo, hi)``, iteration by iteration (so that
        a rebuild writes the rows in the order the chunks did)."""
        fields = {name: np.asarray(getattr(metrics, name)) for name in SCALARS.values()}
        evaluated = np.asarray(metrics.eval_step) >= 0
        for it in range(lo, hi):
            for r in runs:
                arm, seed = self.arms[r // self.seeds], r % self.seeds
                values = scalar_log.sb3_values({k: x[r, it] for k, x in fields.items()}, bool(evaluated[r, it]))
                values[FPS] = fps
                step = (it + 1) * self.n_steps
                yield Row(keys=(arm, seed, it, step), run=(arm, f"seed_{seed}"), step=step, values=values)

    def append(self, metrics, runs: range, lo: int, hi: int, chunk_s: float) -> None:
        """Log iterations ``[lo, hi)`` of runs ``runs`` (host metrics ``[R, iterations]``, the run
        axis padded or not), trained in ``chunk_s`` seconds."""
        fps = (hi - lo) * self.n_steps / chunk_s if chunk_s > 0 else math.nan
        self._log.append(self._rows(metrics, runs, lo, hi, fps))

    def rebuild(self, metrics, done: list[tuple[range, int]], chunk_s: list[float]) -> None:
        """Rewrite both logs from restored metrics: ``done`` lists ``(runs, iterations done)`` per
        group; ``chunk_s`` the wall times recorded with the checkpoint (the fps of those rows is
        their group's mean, as the per-chunk split of an earlier session is not kept)."""
        fps = self.n_steps / float(np.mean(chunk_s)) if chunk_s else math.nan
        self._log.rebuild([row for runs, it in done for row in self._rows(metrics, runs, 0, it, fps)])

    def close(self) -> None:
        self._log.close()


def read_progress(out) -> dict:
    """``progress.csv`` of a running or interrupted study as ``{(arm, seed): {column: [values]}}``
    (rows in the order written; empty cells are NaN)."""
    rows = scalar_log.read_rows(out, ["arm", "seed"], COLUMNS[2:])
    return {(arm, int(seed)): run for (arm, seed), run in rows.items()}
