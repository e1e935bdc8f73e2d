"""A study's logs while it trains: ``progress.csv`` and TensorBoard event files.

After every chunk the runner hands the host metrics of the iterations it just trained to
:meth:`LiveLog.append`; every run (arm, seed) and iteration becomes one row of
``DIR/progress.csv`` and one TensorBoard step under ``DIR/tb/ARM/seed_K/`` with the scalars SB3's
logger reports (:data:`TAGS`; the step is the run's env steps at the end of the iteration), so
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
from aero_jax.store.scalar_log import (
    EVAL_LENGTH,
    EVAL_REWARD,
    FPS,
    PROGRESS,  # noqa: F401 (re-exported: the live log's names)
    SB3_DERIVED,
    SB3_LOGGED,
    SCALARS,  # noqa: F401
    TB_DIR,  # noqa: F401 (re-exported)
    Row,
    ScalarLog,
)  # re-exported
from aero_jax.task.evaluation import EVAL_STEPS

KEYS = ["arm", "seed", "iteration", "env_steps"]
COLUMNS = [*KEYS, *SCALARS, FPS]
"""The columns the study's and the device's logs share, first in both (``python -m aero_jax.hardware
train`` writes its own after them)."""
TAGS = [*SCALARS, FPS, *SB3_DERIVED, *SB3_LOGGED]
"""The study's tags: the shared ones, then SB3's derived ones, then SB3's logged ones (the
columns of a study's ``progress.csv`` in this order; a log written before the later ones reads
with them NaN)."""
STUDY_COLUMNS = [*KEYS, *TAGS]


class LiveLog:
    """The logs of one sweep output directory ``out`` (process 0 writes them).

    ``arms``/``seeds`` name the runs of the arm-major run axis, ``n_steps`` is the env steps per
    iteration of one run, ``learning_rates`` each run's learning rate (``[R]``, default SB3's
    3e-4 for every run). ``tensorboard=False`` writes the CSV only.

    ``time/fps`` is SB3's: a run's env steps since its group started training over the seconds
    since then (the chunks' wall times, an iteration's share of its chunk's; every session's).
    """

    def __init__(
        self,
        out,
        arms: list[str],
        seeds: int,
        n_steps: int,
        tensorboard: bool = True,
        learning_rates=None,
        chunk_iterations: int | None = None,
    ):
        self.arms, self.seeds, self.n_steps = list(arms), seeds, n_steps
        n_runs = len(self.arms) * seeds
        self.learning_rates = np.broadcast_to(
            np.asarray(3e-4 if learning_rates is None else learning_rates, np.float64), (n_runs,)
        )
        self.chunk_iterations = chunk_iterations
        self._elapsed: dict[int, float] = {}  # seconds trained so far by the group whose first run is the key
        self._log = ScalarLog(out, KEYS, TAGS, tensorboard=tensorboard)

    @property
    def out(self):
        return self._log.out

    @property
    def tensorboard(self) -> bool:
        return self._log.tensorboard

    def _rows(self, metrics, runs: range, lo: int, hi: int, elapsed_before: float, chunk_s: float):
        """The rows of runs ``runs`` and iterations ``[lo, hi)``, iteration by iteration (so that
        a rebuild writes the rows in the order the chunks did); the group had trained
        ``elapsed_before`` seconds before these iterations, which took ``chunk_s``."""
        fields = {name: np.asarray(getattr(metrics, name)) for name in SCALARS.values()}
        nan = np.full(np.shape(metrics.eval_step), np.nan, np.float32)
        # Metrics of a record without SB3's logged values (hand-made ones, an older aero_jax's): NaN.
        logged = {name: np.asarray(getattr(metrics, name, nan)) for name in SB3_LOGGED.values()}
        eval_step = np.asarray(metrics.eval_step)
        evaluated = eval_step >= 0
        crashed = np.asarray(getattr(metrics, "eval_crashed", np.zeros(eval_step.shape, bool)), bool)
        for it in range(lo, hi):
            step = (it + 1) * self.n_steps
            fps = scalar_log.sb3_fps(step, elapsed_before + (it + 1 - lo) / (hi - lo) * chunk_s)
            for r in runs:
                arm, seed = self.arms[r // self.seeds], r % self.seeds
                values = scalar_log.sb3_values({k: x[r, it] for k, x in fields.items()}, bool(evaluated[r, it]))
                values[FPS] = fps
                values.update(scalar_log.sb3_logged({k: x[r, it] for k, x in logged.items()}))
                values.update(
                    scalar_log.sb3_derived(
                        step,
                        self.learning_rates[r],
                        fields["eval_deviation"][r, it],
                        bool(evaluated[r, it]),
                        bool(crashed[r, it]),
                        EVAL_STEPS,
                    )
                )
                # SB3's EvalCallback dumps its tags at the evaluation's step, not the rollout's end.
                at_eval = {EVAL_REWARD: int(eval_step[r, it]), EVAL_LENGTH: int(eval_step[r, it])}
                yield Row(
                    keys=(arm, seed, it, step),
                    run=(arm, f"seed_{seed}"),
                    step=step,
                    values=values,
                    tag_steps=at_eval if evaluated[r, it] else {},
                )

    def append(self, metrics, runs: range, lo: int, hi: int, chunk_s: float) -> None:
        """Log iterations ``[lo, hi)`` of runs ``runs`` (host metrics ``[R, iterations]``, the run
        axis padded or not), trained in ``chunk_s`` seconds."""
        before = self._elapsed.get(runs.start, 0.0) if lo > 0 else 0.0
        self._elapsed[runs.start] = before + chunk_s
        self._log.append(self._rows(metrics, runs, lo, hi, before, chunk_s))

    def rebuild(self, metrics, done: list[tuple[range, int]], chunk_s: list[float]) -> None:
        """Rewrite both logs from restored metrics: ``done`` lists ``(runs, iterations done)`` per
        group; ``chunk_s`` the wall times of every chunk recorded with the checkpoint, group after
        group (with ``chunk_iterations`` known, each row's fps is that of its chunk; without, the
        mean chunk's)."""
        rows, k = [], 0
        for runs, it in done:
            n = self.chunk_iterations or 1
            elapsed = 0.0
            for lo in range(0, it, n):
                hi = min(lo + n, it)
                if self.chunk_iterations and k < len(chunk_s):
                    seconds = chunk_s[k]
                else:
                    seconds = (hi - lo) * float(np.mean(chunk_s)) if chunk_s else math.nan
                rows += self._rows(metrics, runs, lo, hi, elapsed, seconds)
                elapsed, k = elapsed + seconds, k + 1
            self._elapsed[runs.start] = elapsed
        self._log.rebuild(rows)

    def close(self) -> None:
        self._log.close()


def read_progress(out) -> dict:
    """``progress.csv`` of a running or interrupted study as ``{(arm, seed): {column: [values]}}``
    (rows in the order written; empty cells are NaN)."""
    rows = scalar_log.read_rows(out, ["arm", "seed"], STUDY_COLUMNS[2:])
    return {(arm, int(seed)): run for (arm, seed), run in rows.items()}
