"""``python -m aero_jax.analysis.peek DIR``: the curves and the evaluations so far of a running or
interrupted study, from its ``progress.csv``.

    python -m aero_jax.analysis.peek results/ablations            # -> results/ablations/live/
    python -m aero_jax.analysis.peek results/ablations --out /tmp/now

Writes ``live/curves.png`` (Fig. 2 over the evaluations logged so far) and ``live/table.md``
(per arm: the latest evaluation step every seed has reached, the mean +- std and median
deviation there, the mean voltage, and how many seeds are under 4 deg), without touching the
study: the sweep keeps ``progress.csv`` current after every chunk
(:mod:`aero_jax.sweep.live_log`). Exit status 2 when ``DIR`` has no readable ``progress.csv``.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from aero_jax.store import files
from aero_jax.sweep import live_log, report
from aero_jax.task.evaluation import THRESHOLD_DEG

DEFAULT_SUBDIR = "live"
DEV, VOLT = "eval/mean_deviation_deg", "eval/mean_abs_voltage"


def evaluations(out) -> tuple[list[str], int, np.ndarray, np.ndarray, np.ndarray]:
    """``(arms, seeds, steps [E], deviation [A, S, E], voltage [A, S, E])`` of the evaluations
    logged so far (NaN where a run has not reached that evaluation yet)."""
    runs = live_log.read_progress(out)
    arms = list(dict.fromkeys(a for a, _ in runs))
    seeds = 1 + max(s for _, s in runs)
    steps = sorted({int(st) for r in runs.values() for st, d in zip(r["env_steps"], r[DEV]) if np.isfinite(d)})
    col = {s: k for k, s in enumerate(steps)}
    dev = np.full((len(arms), seeds, len(steps)), np.nan)
    volt = np.full_like(dev, np.nan)
    for (arm, seed), r in runs.items():
        for st, d, v in zip(r["env_steps"], r[DEV], r[VOLT]):
            if np.isfinite(d):
                dev[arms.index(arm), seed, col[int(st)]] = d
                volt[arms.index(arm), seed, col[int(st)]] = v
    return arms, seeds, np.asarray(steps), dev, volt


def table_markdown(arms, seeds, steps, dev, volt) -> str:
    """Each arm at the latest evaluation all its seeds have reached (an in-training evaluation:
    the policy at that step, not the final policy), over the seeds."""
    lines = [f"In-training evaluations logged so far: each arm at the latest one all its {seeds} seeds have reached "
             f"(the policy at that step, not the final policy); mean ± std and median over the seeds.", "",
             "| arm | step | deviation ° (mean ± std) | median ° | mean voltage V | seeds < 4° |",
             "|---|---|---|---|---|---|"]
    for i, arm in enumerate(arms):
        complete = np.where(np.isfinite(dev[i]).all(axis=0))[0]
        if not complete.size:
            lines.append(f"| {arm} | - | - | - | - | - |")
            continue
        e = complete[-1]
        d, v = dev[i, :, e], volt[i, :, e]
        lines.append(f"| {arm} | {int(steps[e]):,} | {d.mean():.2f} ± {d.std():.2f} | {np.median(d):.2f} | "
                     f"{v.mean():.2f} | {int((d < THRESHOLD_DEG).sum())}/{seeds} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.analysis.peek", description=__doc__.split("\n\n")[0])
    p.add_argument("dir", type=Path, help="a running, interrupted or finished study's output directory")
    p.add_argument("--out", type=Path, help=f"where to write (default DIR/{DEFAULT_SUBDIR}/)")
    args = p.parse_args(argv)
    try:
        arms, seeds, steps, dev, volt = evaluations(args.dir)
    except FileNotFoundError:
        print(f"error: {args.dir / live_log.PROGRESS}: missing; the study has not finished its first chunk "
              f"(or was written by an aero_jax without live logs)", file=sys.stderr)
        return 2
    except (OSError, ValueError, KeyError, csv.Error) as err:
        print(f"error: {args.dir / live_log.PROGRESS}: unreadable ({type(err).__name__}: {err})", file=sys.stderr)
        return 2
    out = args.out or args.dir / DEFAULT_SUBDIR
    text = table_markdown(arms, seeds, steps, dev, volt)
    files.atomic_write_text(out / "table.md", text)
    if steps.size:
        report.plot_deviation_curves(steps, dev, arms, arms, seeds, out / "curves.png", title_note=", logged so far")
    print(text, end="")
    print(f"wrote {out}/table.md" + (", curves.png" if steps.size else " (no evaluation yet: no curves)"),
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
