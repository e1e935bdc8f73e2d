"""How many seeds does Table 2 need? Subsets of a large study, cell by cell.

    python -m aero_jax.analysis.seed_stability results/reference/ablations_30seeds --size 10
    python -m aero_jax.analysis.seed_stability results/reference/ablations --size 5 --out /tmp/stab

A study trained with many seeds per arm (30: ``python -m aero_jax.sweep ablations --seeds 30``)
holds many 10-seed studies. For each of Table 2's 27 cells (:data:`.agreement.ROWS` x steps,
deviation, voltage) this draws ``--draws`` subsets of ``--size`` runs per arm (without
replacement, independently per arm, as separate studies would train them), computes the arrow of
each subset under the paper's rule (:func:`.agreement.pattern`) and reports the share of subsets
that give the paper's arrow and the share that give the full study's own arrow. A cell whose
share is near 1 is a conclusion that ten seeds reproduce; one near 0.5 is a coin flip. It also
reports the distribution of the agreement count over the subsets.

Writes ``seed_stability.md``, ``seed_stability.csv`` and ``seed_stability.png`` into ``--out``
(default ``STUDY/seed_stability/``; atomic). ``--sizes 3,5,10,15`` adds the curve over study
sizes (:func:`curve`): ``seed_curve.csv`` and ``seed_curve.png``, per size the share of drawn
studies that reproduce each cell's arrow of the whole study and the agreement count's median and
90 % range. Subsets are drawn from the same runs, so near the study's own size they overlap it
and each other (two subsets of n of N share n²/N runs on average): read the curve where n is at
most about N/2. Exit status 0; 2 for bad input (one line).
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aero_jax.analysis import agreement as ag
from aero_jax.config import ConfigError
from aero_jax.store import files
from aero_jax.task.paper import TABLE2_ARROWS

DRAWS = 2000
"""Subsets drawn per study by default."""


@dataclass(frozen=True)
class Stability:
    """The subsets of one study: per cell the arrows' shares, and the counts over subsets."""

    study: Path
    seeds: int
    size: int
    draws: int
    full: dict  # {(arm, metric): the full study's arrow}
    shares: dict  # {(arm, metric): {"up": share, "down": share, "neutral": share}}
    counts: np.ndarray  # [draws] agreement count of each subset (paper's rule)

    def paper_share(self, arm: str, metric: str) -> float:
        return self.shares[arm, metric][TABLE2_ARROWS[arm][metric]]

    def full_share(self, arm: str, metric: str) -> float:
        return self.shares[arm, metric][self.full[arm, metric]]


def subset_arrows(per_seed: dict, size: int, draws: int, seed: int = 0):
    """``(arrows {(arm, metric): [draws] of "up"/"down"/"neutral"}, counts [draws])`` of
    ``draws`` studies of ``size`` runs per arm drawn without replacement from ``per_seed``
    (``{arm: ArmStats}``, as :func:`.agreement.per_seed_stats` reads them)."""
    rng = np.random.default_rng(seed)
    picks = {a: np.argsort(rng.random((draws, len(per_seed[a].steps))), axis=1)[:, :size] for a in ag.ARMS}
    arrows = {(arm, m): [] for arm, _ in ag.ROWS for m, _ in ag.METRICS}
    counts = np.empty(draws, dtype=int)
    for b, table in enumerate(ag.drawn_tables(per_seed, picks)):
        ours = ag.pattern(table, "paper")
        for key in arrows:
            arrows[key].append(ours[key][0])
        counts[b] = sum(TABLE2_ARROWS[arm][m] == ours[arm, m][0] for arm, m in arrows)
    return {k: np.asarray(v) for k, v in arrows.items()}, counts


def stability(study, size: int = 10, draws: int = DRAWS, seed: int = 0) -> Stability:
    """The seed stability of the finished study in ``study`` (a sweep directory)."""
    study = Path(study)
    per_seed = ag.per_seed_stats(study / "table.csv")
    if per_seed is None:
        raise ConfigError(
            f"{study}: not a finished Table 2 study (needs metrics.npz, manifest.json and the arms "
            f"{', '.join(ag.ARMS)})"
        )
    seeds = min(len(s.steps) for s in per_seed.values())
    if not 2 <= size <= seeds:
        raise ConfigError(f"--size {size}: must be from 2 to the study's {seeds} seeds per arm")
    if draws < 1:
        raise ConfigError(f"--draws {draws}: must be >= 1")
    full_table = {
        a: ag.arm_from_runs(a, np.asarray(s.steps), np.asarray(s.deviation), np.asarray(s.voltage))
        for a, s in per_seed.items()
        if a in ag.ARMS
    }
    full = {k: v[0] for k, v in ag.pattern(full_table, "paper").items()}
    arrows, counts = subset_arrows(per_seed, size, draws, seed)
    shares = {k: {w: float(np.mean(v == w)) for w in ("up", "down", "neutral")} for k, v in arrows.items()}
    return Stability(study, seeds, size, draws, full, shares, counts)


_WORDS = {"up": "↑", "down": "↓", "neutral": "∼"}


def to_markdown(s: Stability) -> str:
    lo, med, hi = np.quantile(s.counts, [0.05, 0.5, 0.95], method="nearest")
    lines = [
        f"Seed stability of `{s.study}`: {s.draws} studies of {s.size} seeds per arm drawn (without "
        f"replacement) from its {s.seeds}; per cell, the share of those studies whose arrow (the paper's rule, "
        f"|z| > 1) is the paper's, and the share that reproduce the {s.seeds}-seed study's own arrow.",
        "",
        "| row | metric | paper | ours at all seeds | share giving the paper's arrow | share giving ours | ↑ / ∼ / ↓ |",
        "|---|---|---|---|---|---|---|",
    ]
    for arm, _ in ag.ROWS:
        for m, title in ag.METRICS:
            sh = s.shares[arm, m]
            lines.append(
                f"| {arm} | {title} | {_WORDS[TABLE2_ARROWS[arm][m]]} | {_WORDS[s.full[arm, m]]} | "
                f"{s.paper_share(arm, m):.2f} | {s.full_share(arm, m):.2f} | "
                f"{sh['up']:.2f} / {sh['neutral']:.2f} / {sh['down']:.2f} |"
            )
    stable = sum(s.full_share(arm, m) >= 0.9 for arm, _ in ag.ROWS for m, _ in ag.METRICS)
    lines += [
        "",
        f"Agreement with the paper over the {s.size}-seed studies: median {med} of {ag.CELLS}, 90 % "
        f"between {lo} and {hi}. Cells whose {s.seeds}-seed arrow {s.size} seeds reproduce in at least 90 % "
        f"of the draws: {stable} of {ag.CELLS}.",
    ]
    return "\n".join(lines) + "\n"


def to_csv(s: Stability) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(
        [
            "arm",
            "metric",
            "paper",
            "full",
            "share_paper",
            "share_full",
            "share_up",
            "share_neutral",
            "share_down",
            "size",
            "draws",
            "seeds",
        ]
    )
    for arm, _ in ag.ROWS:
        for m, _ in ag.METRICS:
            sh = s.shares[arm, m]
            w.writerow(
                [
                    arm,
                    m,
                    TABLE2_ARROWS[arm][m],
                    s.full[arm, m],
                    f"{s.paper_share(arm, m):.4f}",
                    f"{s.full_share(arm, m):.4f}",
                    f"{sh['up']:.4f}",
                    f"{sh['neutral']:.4f}",
                    f"{sh['down']:.4f}",
                    s.size,
                    s.draws,
                    s.seeds,
                ]
            )
    return buf.getvalue()


def curve(study, sizes, draws: int = DRAWS, seed: int = 0) -> list[Stability]:
    """:func:`stability` of ``study`` at each of ``sizes`` (seeds per arm), same draws and seed."""
    sizes = sorted(set(int(n) for n in sizes))
    if not sizes:
        raise ConfigError("--sizes: give at least one size, e.g. --sizes 3,5,10")
    return [stability(study, n, draws, seed) for n in sizes]


def _curve_csv(results: list[Stability]) -> str:
    """One row per size: the count's median and 90 % range, the cells reproduced in >= 90 % of
    the draws, then one column per cell (``arm:metric``) with its share giving the study's arrow."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cells = [(arm, m) for arm, _ in ag.ROWS for m, _ in ag.METRICS]
    w.writerow(
        [
            "size",
            "seeds",
            "draws",
            "count_median",
            "count_p05",
            "count_p95",
            "cells_stable_90",
            *[f"{arm}:{m}" for arm, m in cells],
        ]
    )
    for s in results:
        lo, med, hi = np.quantile(s.counts, [0.05, 0.5, 0.95], method="nearest")
        stable = sum(s.full_share(arm, m) >= 0.9 for arm, m in cells)
        w.writerow([s.size, s.seeds, s.draws, med, lo, hi, stable, *[f"{s.full_share(a, m):.4f}" for a, m in cells]])
    return buf.getvalue()


def _plot_curve(results: list[Stability], path) -> None:
    """Left: per cell, the share of n-seed studies that reproduce the whole study's arrow against
    n (one line per cell, coloured by metric); right: the agreement count with the paper (median
    and 90 % range of the draws) against n."""
    plt = files.pyplot()
    sizes = [s.size for s in results]
    last = results[-1]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5))
    colours = dict(zip([m for m, _ in ag.METRICS], ["tab:blue", "tab:orange", "tab:green"]))
    for arm, _ in ag.ROWS:
        for m, title in ag.METRICS:
            ax.plot(
                sizes,
                [s.full_share(arm, m) for s in results],
                color=colours[m],
                alpha=0.55,
                lw=1.2,
                marker="o",
                ms=3,
                label=title if arm == ag.ROWS[0][0] else None,
            )
    ax.axhline(0.9, color="k", ls=":", lw=1)
    ax.set_xlabel(f"seeds per arm of each drawn study (n, drawn without replacement from {last.seeds})")
    ax.set_ylabel(f"share of {last.draws} draws giving the {last.seeds}-seed study's arrow")
    ax.set_ylim(0, 1.02)
    ax.set_xticks(sizes)
    ax.grid(True, alpha=0.3)
    ax.legend(title="metric (one line per Table 2 row)", fontsize=8)
    ax.set_title(
        f"each of the {ag.CELLS} cells; dotted: 0.9 (near n = {last.seeds} the draws overlap the study)", fontsize=10
    )
    q = np.array([np.quantile(s.counts, [0.05, 0.5, 0.95], method="nearest") for s in results])
    bx.fill_between(sizes, q[:, 0], q[:, 2], color="tab:blue", alpha=0.25, label="90 % of the draws")
    bx.plot(sizes, q[:, 1], color="tab:blue", marker="o", label="median")
    bx.set_xlabel("seeds per arm of each drawn study (n)")
    bx.set_ylabel(f"cells agreeing with the paper (of {ag.CELLS}), paper's rule")
    bx.set_xticks(sizes)
    bx.grid(True, alpha=0.3)
    bx.legend(fontsize=8)
    bx.set_title(f"agreement count over {last.draws} drawn studies per n", fontsize=10)
    fig.tight_layout()
    files.atomic_save_figure(fig, path)


def plot(s: Stability, path) -> None:
    """Left: per cell the share of subsets giving the paper's arrow (colour) with the study's
    own arrow written in; right: the agreement count over the subsets."""
    plt = files.pyplot()
    grid = np.array([[s.paper_share(arm, m) for m, _ in ag.METRICS] for arm, _ in ag.ROWS])
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5.2), gridspec_kw={"width_ratios": [1.3, 1]})
    im = ax.imshow(grid, vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
    for i, (arm, _) in enumerate(ag.ROWS):
        for j, (m, _) in enumerate(ag.METRICS):
            ax.text(
                j,
                i,
                f"{grid[i, j]:.2f}\npaper {_WORDS[TABLE2_ARROWS[arm][m]]} / ours {_WORDS[s.full[arm, m]]}",
                ha="center",
                va="center",
                fontsize=7.5,
            )
    ax.set_xticks(range(len(ag.METRICS)))
    ax.set_xticklabels([t for _, t in ag.METRICS])
    ax.set_yticks(range(len(ag.ROWS)))
    ax.set_yticklabels([a for a, _ in ag.ROWS], fontsize=8)
    fig.colorbar(im, ax=ax, label=f"share of {s.size}-seed studies giving the paper's arrow")
    ax.set_title(f"{s.draws} studies of {s.size} of {s.seeds} seeds per arm", fontsize=10)
    values = np.arange(s.counts.min(), s.counts.max() + 2) - 0.5
    bx.hist(s.counts, bins=values, color="tab:blue", alpha=0.8)
    bx.set_xlabel(f"cells agreeing with the paper (of {ag.CELLS}), paper's rule")
    bx.set_ylabel(f"{s.size}-seed studies")
    bx.set_title(f"agreement count over the {s.draws} subsets (n = {s.size} seeds per arm)", fontsize=10)
    bx.grid(True, alpha=0.3)
    fig.tight_layout()
    files.atomic_save_figure(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.analysis.seed_stability", description=__doc__.split("\n")[0])
    p.add_argument("study", type=Path, help="a finished Table 2 study (a sweep directory) with many seeds per arm")
    p.add_argument("--size", type=int, default=10, help="seeds per arm of each drawn study (default 10)")
    p.add_argument("--draws", type=int, default=DRAWS, help=f"studies drawn (default {DRAWS})")
    p.add_argument("--out", type=Path, help="output directory (default STUDY/seed_stability)")
    p.add_argument("--sizes", help="also the curve over these sizes, comma-separated (e.g. 3,5,10,15)")
    args = p.parse_args(argv)
    try:
        result = stability(args.study, args.size, args.draws)
        sizes = _sizes(args.sizes) if args.sizes is not None else None
        results = curve(args.study, sizes, args.draws) if sizes is not None else None
    except ConfigError as err:
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    out = args.out or args.study / "seed_stability"
    try:
        out.mkdir(parents=True, exist_ok=True)
        text = to_markdown(result)
        files.atomic_write_text(out / "seed_stability.md", text)
        files.atomic_write_text(out / "seed_stability.csv", to_csv(result))
        plot(result, out / "seed_stability.png")
        if results is not None:
            files.atomic_write_text(out / "seed_curve.csv", _curve_csv(results))
            _plot_curve(results, out / "seed_curve.png")
    except OSError as err:
        print(f"error: --out {out}: {err.strerror or err}", file=sys.stderr)
        return 2
    print(text, end="")
    return 0


def _sizes(text: str) -> list[int]:
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(f"--sizes {text!r}: give whole numbers separated by commas, e.g. 3,5,10") from None


if __name__ == "__main__":
    sys.exit(main())
