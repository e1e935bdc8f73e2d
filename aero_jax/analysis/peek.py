"""``python -m aero_jax.analysis.peek DIR``: the curves and the evaluations so far of a running or
interrupted study, from its ``progress.csv``.

    python -m aero_jax.analysis.peek results/ablations            # -> results/ablations/live/
    python -m aero_jax.analysis.peek results/ablations --out /tmp/now

Writes ``live/curves.png`` (Fig. 2 over the evaluations logged so far) and ``live/table.md``
(per arm: the latest evaluation step every seed has reached, the mean +- std and median
deviation there, the mean voltage, and how many seeds are under 4 deg), without touching the
study: the sweep keeps ``progress.csv`` current after every chunk
(:mod:`aero_jax.sweep.live_log`). A last row cut mid-line (a write a crash stopped) is left out
with a warning. Exit status 2 with one line when ``DIR`` has no readable ``progress.csv``, none
with a row yet (the study is compiling), or ``--out`` cannot be written.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

from aero_jax.store import files
from aero_jax.sweep import live_log, report
from aero_jax.task.evaluation import THRESHOLD_DEG

DEFAULT_SUBDIR = "live"
DEV, VOLT = "eval/mean_deviation_deg", "eval/mean_abs_voltage"


def _read_progress(out) -> tuple[dict, bool]:
    """``progress.csv`` as :func:`aero_jax.sweep.live_log.read_progress` gives it, and whether its
    last row was cut mid-line (a write that a crash or a full disk stopped: that row is left
    out, the rows before are whole). ``ValueError`` naming the line for a malformed row."""
    path = Path(out) / live_log.PROGRESS
    text = path.read_text(encoding="utf-8")
    cut = bool(text) and not text.endswith("\n")
    lines = text.splitlines(keepends=True)
    if cut:
        lines = lines[:-1]
    reader = csv.reader(lines)
    header = next(reader, None)
    if header is None:
        return {}, cut
    missing = [c for c in live_log.COLUMNS if c not in header]
    if missing:
        raise ValueError(f"its header lacks {', '.join(missing)}")
    col = {c: header.index(c) for c in live_log.COLUMNS}
    runs: dict = {}
    for n, row in enumerate(reader, start=2):
        if len(row) != len(header):
            raise ValueError(f"line {n} has {len(row)} cells, the header {len(header)}")
        run = runs.setdefault((row[col["arm"]], int(row[col["seed"]])), {c: [] for c in live_log.COLUMNS[2:]})
        for c in live_log.COLUMNS[2:]:
            run[c].append(float(row[col[c]]) if row[col[c]] != "" else np.nan)
    return runs, cut


def evaluations(out, runs: dict | None = None) -> tuple[list[str], int, np.ndarray, np.ndarray, np.ndarray]:
    """``(arms, seeds, steps [E], deviation [A, S, E], voltage [A, S, E])`` of the evaluations
    logged so far (NaN where a run has not reached that evaluation yet); no arms when
    ``progress.csv`` holds its header only (the study is compiling)."""
    runs = _read_progress(out)[0] if runs is None else runs
    arms = list(dict.fromkeys(a for a, _ in runs))
    seeds = 1 + max((s for _, s in runs), default=-1)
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
    lines = [
        f"In-training evaluations logged so far: each arm at the latest one all its {seeds} seeds have reached "
        f"(the policy at that step, not the final policy); mean ± std and median over the seeds.",
        "",
        "| arm | step | deviation ° (mean ± std) | median ° | mean voltage V | seeds < 4° |",
        "|---|---|---|---|---|---|",
    ]
    for i, arm in enumerate(arms):
        complete = np.where(np.isfinite(dev[i]).all(axis=0))[0]
        if not complete.size:
            lines.append(f"| {_md(arm)} | - | - | - | - | - |")
            continue
        e = complete[-1]
        d, v = dev[i, :, e], volt[i, :, e]
        lines.append(
            f"| {_md(arm)} | {int(steps[e]):,} | {d.mean():.2f} ± {d.std():.2f} | {np.median(d):.2f} | "
            f"{v.mean():.2f} | {int((d < THRESHOLD_DEG).sum())}/{seeds} |"
        )
    return "\n".join(lines) + "\n"


def _md(text: str) -> str:
    """A markdown table cell (an arm's ``|`` escaped: ``baseline+norm|dead_zone=1V``)."""
    return str(text).replace("|", "\\|")


def main(argv=None) -> int:
    from aero_jax.sweep.cli import OneLineParser

    p = OneLineParser(prog="python -m aero_jax.analysis.peek", description=__doc__.split("\n\n")[0])
    p.add_argument("dir", type=Path, help="a running, interrupted or finished study's output directory")
    p.add_argument("--out", type=Path, help=f"where to write (default DIR/{DEFAULT_SUBDIR}/)")
    args = p.parse_args(argv)
    progress = args.dir / live_log.PROGRESS
    try:
        runs, cut = _read_progress(args.dir)
        arms, seeds, steps, dev, volt = evaluations(args.dir, runs)
    except FileNotFoundError:
        print(
            f"error: {progress}: missing; the study has not finished its first chunk "
            f"(or was written by an aero_jax without live logs)",
            file=sys.stderr,
        )
        return 2
    except (OSError, ValueError, KeyError, csv.Error) as err:
        print(f"error: {progress}: unreadable ({type(err).__name__}: {' '.join(str(err).split())})", file=sys.stderr)
        return 2
    if not arms:
        print(
            f"error: {progress}: no rows yet (the study is compiling or in its first chunk); peek again after "
            f"its first chunk",
            file=sys.stderr,
        )
        return 2
    if cut:
        print(
            f"warning: {progress}: its last row was cut mid-line (a write stopped by a crash or a full disk); left out",
            file=sys.stderr,
        )
    out = args.out or args.dir / DEFAULT_SUBDIR
    text = table_markdown(arms, seeds, steps, dev, volt)
    try:
        files.atomic_write_text(out / "table.md", text)
        if steps.size:
            report.plot_deviation_curves(
                steps, dev, arms, arms, seeds, out / "curves.png", title_note=", logged so far"
            )
    except OSError as err:
        print(f"error: --out {out}: cannot write there ({err.strerror or err})", file=sys.stderr)
        return 2
    print(text, end="")
    print(
        f"wrote {out}/table.md" + (", curves.png" if steps.size else " (no evaluation yet: no curves)"), file=sys.stderr
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
