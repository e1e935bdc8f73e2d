"""How far a finished study reproduces the paper's Table 2 significance pattern, cell by cell.

    python -m aero_jax.analysis.agreement results/reference/ablations results/reference/ablations_dead_zone_1V
    python -m aero_jax.analysis.agreement results/reference/ablations/table.csv --out agreement.md
    python -m aero_jax.analysis.agreement --series 0=results/reference/ablations \\
        1.0=results/reference/ablations_dead_zone_1V --out-dir results/reference/dead_zone_series

Table 2's nine one-factor rows (Baseline + normalization / + random targets / + long episodes /
+ random initial pitch against Baseline; New setting - normalization / - random targets / - long
episodes / - random initial pitch / + action penalty against New setting) times steps to 4 deg,
deviation and voltage make 27 cells. In each the paper says better (up), worse (down) or
neither (neutral) by |z| > 1 (:data:`aero_jax.task.paper.TABLE2_ARROWS`, typed in from the
paper). Ours is computed from the study's ``table.csv`` means, stds and success rates with the
report's own rules (:func:`aero_jax.sweep.report.z_score`, ``steps_z``, ``arrow``,
``steps_arrow``), against the paper's reference of the row, not from the table's own z columns
(which the report wrote from the same rules: a difference between the two is noted below the
table). Two rules for the steps' z (``--rule``; both counts are printed): ``paper`` (the
default) computes it from a single successful run too, as the paper's Table 2 does with its
"940000 +- 0"; ``strict`` needs two successful runs on each side. Without a z the arrow says who
reached 4 deg (the paper's "n/a" up arrow where the reference never did), else neutral.

The count is a statistic of ten seeds, so it moves with them: where the study's per-seed
results are at hand (a sweep directory with ``metrics.npz`` and ``manifest.json``), the seeds of
every arm are drawn with replacement ``--resamples`` times and the count recomputed, reported
as "23 of 27 (90 % of resamples 20-23)".

A table argument is a ``table.csv`` or a sweep directory holding one. Exit status 0; 2 for bad
input (a missing or unreadable file, a table without the nine rows and their references or
without a needed column, a non-numeric or non-finite cell), one line naming the file.

``--series DEAD_BAND=DIR ...`` (dead band in V) writes ``dead_zone_series.png`` and
``dead_zone_series.md`` into ``--out-dir``: against the dead band, the agreement count, the
Baseline's success rate and final deviation, New setting without normalization's steps to
4 deg and the penalized policy's voltage, with the paper's values (:data:`TABLE2`) as lines.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aero_jax import stats as st
from aero_jax.config import ConfigError
from aero_jax.sweep.report import (
    ARM_COLUMNS,
    MIN_SUCCESSES_FOR_Z,
    STRICT_MIN_SUCCESSES,
    ArmStats,
    arrow,
    steps_arrow,
    steps_z,
    z_score,
)
from aero_jax.task.paper import TABLE2, TABLE2_ARROWS

ROWS = [
    ("baseline+norm", "baseline"),
    ("baseline+random_targets", "baseline"),
    ("baseline+long_episodes", "baseline"),
    ("baseline+random_initial_pitch", "baseline"),
    ("new_setting-norm", "new_setting"),
    ("new_setting-random_targets", "new_setting"),
    ("new_setting-long_episodes", "new_setting"),
    ("new_setting-random_initial_pitch", "new_setting"),
    ("new_setting+action_penalty", "new_setting"),
]
"""Table 2's one-factor rows, in the paper's order, each with the reference its arrows are against."""

METRICS = [("steps", "steps to 4°"), ("deviation", "deviation"), ("voltage", "voltage")]
CELLS = len(ROWS) * len(METRICS)
ARMS = list(dict.fromkeys([a for row in ROWS for a in row[::-1]]))
"""The arms a table must hold: the nine rows and their two references."""

COLUMNS = ["arm", "seeds", *ARM_COLUMNS]
"""The ``table.csv`` columns the pattern is computed from."""
Z_COLUMNS = {"steps": "z_steps", "deviation": "z_deviation", "voltage": "z_voltage"}
"""The table's own z columns (optional): only for the consistency note."""

_WORDS = {"up": "↑ better", "down": "↓ worse", "neutral": "∼ neither"}

RULES = {"paper": MIN_SUCCESSES_FOR_Z, "strict": STRICT_MIN_SUCCESSES}
"""The steps' z rules by name: the fewest successful runs each side needs."""
RULE_WORDS = {
    "paper": "the paper's rule (a steps z from one successful run too)",
    "strict": "the strict rule (a steps z needs two successful runs a side)",
}
RESAMPLES = 2000
"""Default resamples of the seeds for the count's distribution."""
RESAMPLE_RANGE = (0.05, 0.95)
"""The quantiles of the resampled counts reported (a 90 % range)."""


@dataclass(frozen=True)
class Arm:
    """One arm's row of a ``table.csv``, parsed and checked."""

    arm: str
    seeds: int
    successes: int
    steps: tuple  # (mean, std) over the successful runs; (None, None) without any
    deviation: tuple  # (mean, std)
    voltage: tuple  # (mean, std)
    z: dict  # the table's own z per metric whose column the table has (None: an empty cell)

    @property
    def success_rate(self) -> float:
        return self.successes / self.seeds

    def stats(self) -> ArmStats:
        """An :class:`ArmStats` whose steps have this row's success count, mean and population std
        (all that :func:`steps_z` reads of them): ``successes - 1`` runs at one value and one
        above it, -1 for the runs that never reached 4 deg. The deviation and voltage are given
        to :func:`z_score` directly and left empty here."""
        m, s = self.steps
        k = self.successes
        if k == 0:
            ok = np.zeros(0)
        elif k == 1:
            ok = np.array([m])
        else:  # mean m, population std s, all >= 0 whenever such steps can exist (checked on reading)
            low = max(m - s / math.sqrt(k - 1), 0.0)
            ok = np.array([low] * (k - 1) + [m + s * math.sqrt(k - 1)])
        steps = np.concatenate([ok, -np.ones(self.seeds - k)])
        return ArmStats(self.arm, self.arm, None, self.seeds, steps, np.zeros(0), np.zeros(0))


def _table_path(path) -> Path:
    """``path`` itself, or ``path/table.csv`` when it is a directory."""
    path = Path(path)
    return path / "table.csv" if path.is_dir() else path


def _number(path, arm, col, text, required=True):
    if text is None or text.strip() == "":
        if required:
            raise ConfigError(f"{path}: arm {arm}: column {col} is empty")
        return None
    try:
        v = float(text)
    except ValueError:
        raise ConfigError(f"{path}: arm {arm}: column {col}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise ConfigError(f"{path}: arm {arm}: column {col}: {text!r} is not a finite number")
    return v


def _parse_arm(path, r: dict, has_z: set) -> Arm:
    arm = r["arm"]
    seeds_f = _number(path, arm, "seeds", r["seeds"])
    if seeds_f < 1 or seeds_f != int(seeds_f):
        raise ConfigError(f"{path}: arm {arm}: seeds {r['seeds']!r} is not a positive integer")
    seeds = int(seeds_f)
    rate = _number(path, arm, "success_rate", r["success_rate"])
    if not 0 <= rate <= 1 or abs(rate * seeds - round(rate * seeds)) > 1e-3:
        raise ConfigError(f"{path}: arm {arm}: success_rate {r['success_rate']!r} is not a share of {seeds} seeds")
    k = int(round(rate * seeds))
    sm = _number(path, arm, "steps_to_4_mean", r["steps_to_4_mean"], required=k > 0)
    ss = _number(path, arm, "steps_to_4_std", r["steps_to_4_std"], required=k > 0)
    if k == 0 and (sm is not None or ss is not None):
        raise ConfigError(f"{path}: arm {arm}: steps to 4 deg given with a success rate of 0")
    if k > 0 and (sm < 0 or ss < 0 or (k == 1 and ss != 0) or ss > sm * math.sqrt(k - 1) * (1 + 1e-5)):
        raise ConfigError(
            f"{path}: arm {arm}: steps to 4 deg {r['steps_to_4_mean']} +- {r['steps_to_4_std']} "
            f"cannot come from {k} non-negative runs"
        )
    dev = tuple(_number(path, arm, f"deviation_{x}", r[f"deviation_{x}"]) for x in ("mean", "std"))
    volt = tuple(_number(path, arm, f"voltage_{x}", r[f"voltage_{x}"]) for x in ("mean", "std"))
    for col, v in (("deviation_std", dev[1]), ("voltage_std", volt[1])):
        if v < 0:
            raise ConfigError(f"{path}: arm {arm}: column {col} is negative")
    z = {m: _number(path, arm, c, r[c], required=False) for m, c in Z_COLUMNS.items() if c in has_z}
    return Arm(arm, seeds, k, (sm, ss), dev, volt, z)


def read_table(path) -> dict[str, Arm]:
    """``{arm: Arm}`` of the eleven arms Table 2's pattern needs, from a ``table.csv`` (or a
    sweep directory); :class:`ConfigError` naming the file otherwise."""
    path = _table_path(path)
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
            header = reader.fieldnames or []
    except OSError as err:
        raise ConfigError(f"{path}: cannot read ({err.strerror or err})") from None
    except (UnicodeDecodeError, csv.Error) as err:
        raise ConfigError(f"{path}: not a CSV table ({err})") from None
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ConfigError(f"{path}: not a sweep table.csv: no column {', '.join(missing)}")
    by_arm: dict[str, dict] = {}
    for r in rows:
        if r.get("arm") in ARMS:
            if r["arm"] in by_arm:
                raise ConfigError(f"{path}: arm {r['arm']} appears twice")
            by_arm[r["arm"]] = r
    absent = [a for a in ARMS if a not in by_arm]
    if absent:
        raise ConfigError(
            f"{path}: no row for arm {', '.join(absent)} (Table 2's pattern needs all of {', '.join(ARMS)})"
        )
    if "reference" in header:
        for arm, ref in ROWS:
            given = (by_arm[arm].get("reference") or "").strip()
            if given and given != ref:
                raise ConfigError(f"{path}: arm {arm} has reference {given}; the paper's row is against {ref}")
    has_z = {c for c in Z_COLUMNS.values() if c in header}
    return {a: _parse_arm(path, by_arm[a], has_z) for a in ARMS}


def pattern(table: dict[str, Arm], rule: str = "paper") -> dict[tuple[str, str], tuple[str, float]]:
    """``{(arm, metric): (arrow, z)}`` of the nine rows against their references, from the means,
    stds and success rates (z NaN where undefined), the steps' z by ``rule`` (:data:`RULES`)."""
    out = {}
    for arm, ref in ROWS:
        a, r = table[arm], table[ref]
        z = steps_z(a.stats(), r.stats(), min_successes=RULES[rule])
        out[arm, "steps"] = (steps_arrow(z, a.success_rate, r.success_rate), z)
        for metric in ("deviation", "voltage"):
            z = z_score(*getattr(a, metric), *getattr(r, metric))
            out[arm, metric] = (arrow(z), z)
    return out


def table_z_pattern(table: dict[str, Arm]) -> dict[tuple[str, str], str | None]:
    """``{(arm, metric): arrow}`` from the table's own z columns, the report's way (an empty z:
    undefined; an empty steps z falls back to who reached 4 deg). None where the table has no
    such column or leaves it empty in all nine rows (a hand-made table without z)."""
    out = {}
    filled = {m for arm, _ in ROWS for m, v in table[arm].z.items() if v is not None}
    for arm, ref in ROWS:
        a, r = table[arm], table[ref]
        for metric in Z_COLUMNS:
            if metric not in filled:
                out[arm, metric] = None
                continue
            z = math.nan if a.z[metric] is None else a.z[metric]
            out[arm, metric] = steps_arrow(z, a.success_rate, r.success_rate) if metric == "steps" else arrow(z)
    return out


@dataclass(frozen=True)
class Agreement:
    path: Path
    table: dict
    cells: list  # [(arm, metric, paper arrow, our arrow, our z)] under ``rule``
    mismatched_z_columns: list  # [(arm, metric)] where the table's own z columns give another arrow
    rule: str = "paper"
    counts: dict | None = None  # {rule: count} under every rule of RULES
    resampled: np.ndarray | None = None  # [resamples] counts over seeds drawn with replacement; None: no per-seed data

    @property
    def count(self) -> int:
        return sum(p == o for _, _, p, o, _ in self.cells)

    def resample_range(self) -> tuple[int, int] | None:
        """The 90 % range (:data:`RESAMPLE_RANGE`) of the resampled counts; None without them."""
        if self.resampled is None or not len(self.resampled):
            return None
        lo, hi = np.quantile(self.resampled, RESAMPLE_RANGE, method="nearest")
        return int(lo), int(hi)

    def headline(self) -> str:
        """``"23 of 27 (90 % of resamples 20-23)"`` (the range only where there are resamples)."""
        rng = self.resample_range()
        tail = "" if rng is None else f" (90 % of resamples {rng[0]}-{rng[1]})"
        return f"{self.count} of {CELLS}{tail}"


def _count(table: dict[str, Arm], rule: str) -> int:
    ours = pattern(table, rule)
    return sum(TABLE2_ARROWS[arm][m] == ours[arm, m][0] for arm, _ in ROWS for m, _ in METRICS)


def agreement(path, rule: str = "paper", resamples: int = RESAMPLES, seed: int = 0) -> Agreement:
    """The 27 cells of the table at ``path`` beside the paper's, under ``rule``; the count under
    every rule; and, where the study's per-seed results sit beside the table, the count's
    distribution over ``resamples`` draws of the seeds with replacement."""
    if rule not in RULES:
        raise ConfigError(f"--rule {rule!r}: valid rules: {', '.join(RULES)}")
    table = read_table(path)
    ours = pattern(table, rule)
    cells = [(arm, m, TABLE2_ARROWS[arm][m], *ours[arm, m]) for arm, _ in ROWS for m, _ in METRICS]
    own = table_z_pattern(table)
    report_rule = pattern(table, "paper")  # the rule the tables' z columns are written with
    mismatched = [
        (arm, m)
        for arm, _ in ROWS
        for m, _ in METRICS
        if own[arm, m] is not None and own[arm, m] != report_rule[arm, m][0]
    ]
    counts = {r: _count(table, r) for r in RULES}
    per_seed = per_seed_stats(_table_path(path))
    resampled = None if per_seed is None or resamples <= 0 else resample_counts(per_seed, rule, resamples, seed)
    return Agreement(_table_path(path), table, cells, mismatched, rule, counts, resampled)


def per_seed_stats(path: Path) -> dict[str, ArmStats] | None:
    """The per-seed statistics of the study whose ``table.csv`` is ``path``, when its directory
    holds ``metrics.npz`` and ``manifest.json`` (None otherwise: a bare or hand-made table)."""
    study = path.parent
    if not ((study / "metrics.npz").is_file() and (study / "manifest.json").is_file()):
        return None
    from aero_jax.analysis.rerender import arm_stats_from_files

    stats, _ = arm_stats_from_files(study)
    by_arm = {s.arm: s for s in stats}
    return by_arm if all(a in by_arm for a in ARMS) else None


def arm_from_runs(name: str, steps, deviation, voltage) -> Arm:
    """An :class:`Arm` row (population stds, as ``table.csv``) from one draw of runs."""
    ok = steps[steps >= 0].astype(float)
    st = (float(ok.mean()), float(ok.std())) if ok.size else (None, None)
    return Arm(
        name,
        len(steps),
        int(ok.size),
        st,
        (float(np.mean(deviation)), float(np.std(deviation))),
        (float(np.mean(voltage)), float(np.std(voltage))),
        {},
    )


def drawn_tables(per_seed: dict[str, ArmStats], picks: dict[str, np.ndarray]):
    """For each row ``b`` of ``picks`` (``{arm: [draws, k] run indices}``), the table of
    :data:`ARMS` rows those runs give: the one loop of the resampling and the seed subsets."""
    for b in range(len(picks[ARMS[0]])):
        table = {}
        for a in ARMS:
            s, idx = per_seed[a], picks[a][b]
            table[a] = arm_from_runs(
                a, np.asarray(s.steps)[idx], np.asarray(s.deviation)[idx], np.asarray(s.voltage)[idx]
            )
        yield table


def resample_counts(
    per_seed: dict[str, ArmStats], rule: str = "paper", resamples: int = RESAMPLES, seed: int = 0
) -> np.ndarray:
    """``[resamples]`` agreement counts, each from every arm's seeds drawn with replacement
    (independently per arm, as many as it has), under ``rule``."""
    rng = np.random.default_rng(seed)
    draws = {a: rng.integers(0, len(per_seed[a].steps), size=(resamples, len(per_seed[a].steps))) for a in ARMS}
    return np.array([_count(table, rule) for table in drawn_tables(per_seed, draws)], dtype=int)


def _z_text(arm, metric, z, table) -> str:
    if math.isfinite(z):
        return f"{z:+.2f}"
    a, r = table[arm], table[dict(ROWS)[arm]]
    if metric == "steps":
        return f"n/a ({a.success_rate:.0%} vs {r.success_rate:.0%} reached 4°)"
    return "n/a"


def to_markdown(result: Agreement) -> str:
    """The cells as a markdown table, then the count (under both rules, with its resampling range)."""
    lines = [
        f"Agreement with the paper's Table 2: `{result.path}`",
        "",
        "| arm | metric | paper | ours | our z | agree |",
        "|---|---|---|---|---|---|",
    ]
    for arm, metric, paper, ours, z in result.cells:
        lines.append(
            f"| {arm} | {dict(METRICS)[metric]} | {_WORDS[paper]} | {_WORDS[ours]} | "
            f"{_z_text(arm, metric, z, result.table)} | {'yes' if paper == ours else 'no'} |"
        )
    per = ", ".join(
        f"{title} {sum(p == o for _, m, p, o, _ in result.cells if m == key)} of {len(ROWS)}" for key, title in METRICS
    )
    lines += ["", f"agree in {result.count} of {CELLS} cells ({per}), under {RULE_WORDS[result.rule]}."]
    others = [f"{result.counts[r]} of {CELLS} under {RULE_WORDS[r]}" for r in RULES if r != result.rule]
    if result.counts and others:
        lines.append("The same table: " + "; ".join(others) + ".")
    rng = result.resample_range()
    if rng is not None:
        lines.append(
            f"Resampling the seeds (each arm's runs drawn with replacement, {len(result.resampled)} times): "
            f"**{result.headline()}**; the count is a statistic of the seeds, not a fixed property."
        )
    else:
        lines.append("No per-seed results beside this table (metrics.npz and manifest.json): no resampling.")
    if result.mismatched_z_columns:
        lines.append(
            "Note: the table's own z columns give another arrow in "
            + ", ".join(f"{a} {m}" for a, m in result.mismatched_z_columns)
            + "."
        )
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------
# The dead-band series
# --------------------------------------------------------------------------------------

SERIES_PANELS = [
    ("agreement", "cells agreeing with Table 2", None),
    ("baseline_success", "Baseline: runs reaching 4° (k of n)", "baseline"),
    ("baseline_deviation", "Baseline: final deviation [°]", "baseline"),
    ("no_norm_steps", "New setting − normalization:\nsteps to 4°", "new_setting-norm"),
    ("penalty_voltage", "New setting + action penalty:\nvoltage [V]", "new_setting+action_penalty"),
]
"""(key, title, arm) of the series' panels."""


def _parse_series(items) -> list[tuple[float, Path]]:
    """``["DEAD_BAND=DIR", ...]`` as ``[(dead band [V], table path)]`` sorted by the dead band."""
    out = []
    for item in items:
        band, sep, where = item.partition("=")
        try:
            v = float(band)
        except ValueError:
            v = math.nan
        if not sep or not where or not math.isfinite(v) or v < 0:
            raise ConfigError(f"--series {item!r}: expected DEAD_BAND=DIR, a dead band >= 0 in V (e.g. 1.0=results/x)")
        out.append((v, Path(where)))
    bands = [b for b, _ in out]
    if len(set(bands)) != len(bands):
        raise ConfigError(f"--series: a dead band given twice ({', '.join(f'{b:g}' for b in bands)})")
    return sorted(out, key=lambda t: t[0])


def _series_points(series, rule: str = "paper", resamples: int = RESAMPLES) -> list[dict]:
    """Per ``(dead band, path)``: the dead band, the path, the agreement (under ``rule``, under
    every rule, and its resampling range) and the plotted values."""
    points = []
    for band, path in series:
        result = agreement(path, rule, resamples)
        t = result.table
        per_metric = {m: sum(p == o for _, mm, p, o, _ in result.cells if mm == m) for m, _ in METRICS}
        points.append(
            {
                "band": band,
                "path": result.path,
                "agreement": result.count,
                "per_metric": per_metric,
                "counts": result.counts,
                "range": result.resample_range(),
                "rule": rule,
                "baseline_success": t["baseline"].success_rate,
                "baseline_deviation": t["baseline"].deviation,
                "no_norm_steps": t["new_setting-norm"].steps,
                "no_norm_success": t["new_setting-norm"].success_rate,
                "penalty_voltage": t["new_setting+action_penalty"].voltage,
                "seeds": {a: t[a].seeds for a in ("baseline", "new_setting-norm")},
            }
        )
    return points


def _ms(ms, digits=2, steps=False) -> str:
    m, s = ms
    if m is None:
        return "n/a"
    return f"{m:,.0f} ± {s:,.0f}" if steps else f"{m:.{digits}f} ± {s:.{digits}f}"


def _series_markdown(points) -> str:
    """The series as a markdown table, one row per dead band and the paper's row."""
    p = TABLE2
    rule = points[0]["rule"] if points else "paper"
    other = [r for r in RULES if r != rule]
    lines = [
        "Table 2 against the motors' dead band: per study, the cells agreeing with the paper's "
        f"significance pattern (of {CELLS}; under {RULE_WORDS[rule]}, with the 90 % range over resamples "
        f"of the seeds and the count under {', '.join(RULE_WORDS[r] for r in other)}) and four of its "
        "numbers (mean ± std over the seeds; Baseline reaching 4°: k of n).",
        "",
        "| dead band [V] | study | agree (of 27) [90 % of resamples] | "
        + " | ".join(f"{r} rule" for r in other)
        + " | Baseline reaching 4° | Baseline deviation [°] "
        "| New setting − normalization: steps to 4° | + action penalty: voltage [V] |",
        "|---|---|---|" + "---|" * len(other) + "---|---|---|---|",
    ]
    for q in points:
        rng = "" if q["range"] is None else f" [{q['range'][0]}-{q['range'][1]}]"
        alt = " | ".join(str(q["counts"][r]) for r in other)
        lines.append(
            f"| {q['band']:g} | `{q['path']}` | {q['agreement']}{rng} | {alt} | {_reached(q, 'baseline')} | "
            f"{_ms(q['baseline_deviation'])} | {_ms(q['no_norm_steps'], steps=True)} "
            f"({_reached(q, 'new_setting-norm')}) | {_ms(q['penalty_voltage'])} |"
        )
    ns = p["new_setting-norm"]["steps"]
    lines.append(
        f"| paper | Table 2 | {CELLS} | "
        + " | ".join(str(CELLS) for _ in other)
        + f" | {round(10 * p['baseline']['steps'][2])} of 10 | {_ms(p['baseline']['deviation'])} | "
        f"{_ms(ns[:2], steps=True)} ({round(10 * ns[2])} of 10) | {_ms(p['new_setting+action_penalty']['voltage'])} |"
    )
    return "\n".join(lines) + "\n"


def _reached(q, arm) -> str:
    """``k of n`` of an arm of a series point (its success rate as the count it is)."""
    key = "baseline_success" if arm == "baseline" else "no_norm_success"
    n = q["seeds"][arm]
    return f"{round(q[key] * n)} of {n}"


def _study_name(path: Path) -> str:
    """A table's study directory as written in the figure: the last two parts of it."""
    d = path.parent if path.name == "table.csv" else path
    return "/".join(d.parts[-2:]) or str(path)


def _plot_series(points, path) -> None:
    """The series' figure: one panel per :data:`SERIES_PANELS` against the dead band (ours: mean
    ± std over the seeds), the paper's value as a dashed line with its ± std band, and a panel
    of notes. (One long function on purpose: five short panels that share one style and scale.)"""
    from aero_jax.store.files import atomic_save_figure, pyplot

    plt = pyplot()
    x = np.array([q["band"] for q in points])
    fig, grid = plt.subplots(2, 3, figsize=(14, 8))
    axes = grid.ravel()
    blue, red = "tab:blue", "tab:red"
    line = dict(color=blue, marker="o", lw=2, ms=7)
    bars = dict(line, capsize=5, label="ours")

    def paper(ax, mean, std=None, text=None):
        ax.axhline(mean, color=red, ls="--", lw=1.6, label=text)
        if std:
            ax.axhspan(mean - std, mean + std, color=red, alpha=0.1)

    def label_points(ax, ys, texts, dy=10):
        for xi, yi, t in zip(x, ys, texts):
            ax.annotate(
                t,
                (xi, yi),
                textcoords="offset points",
                xytext=(0, dy),
                ha="center",
                fontsize=9,
                color=blue,
                bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.8),
            )

    for ax, (key, title, arm) in zip(axes, SERIES_PANELS):
        if key == "agreement":
            width = 0.3 * (np.min(np.diff(x)) if len(x) > 1 else 1.0)
            bottom = np.zeros(len(x))
            for (metric, name), shade in zip(METRICS, ("#9ecae1", "#4292c6", "#08519c")):
                h = np.array([q["per_metric"][metric] for q in points], float)
                ax.bar(x, h, width, bottom=bottom, color=shade, edgecolor="white", label=f"{name} (of {len(ROWS)})")
                for xi, b, hi in zip(x, bottom, h):
                    if hi:
                        ax.text(
                            xi,
                            b + hi / 2,
                            f"{hi:.0f}",
                            ha="center",
                            va="center",
                            fontsize=8.5,
                            color="white" if shade != "#9ecae1" else "black",
                        )
                bottom += h
            for xi, total, q in zip(x, bottom, points):
                top = total
                if q["range"] is not None:  # the count's 90 % range over resamples of the seeds
                    ax.errorbar(
                        [xi],
                        [total],
                        yerr=[[total - q["range"][0]], [q["range"][1] - total]],
                        color="k",
                        capsize=4,
                        lw=1.2,
                    )
                    top = max(total, q["range"][1])
                ax.text(
                    xi,
                    top + 0.6,
                    f"{total:.0f} of {CELLS}",
                    ha="center",
                    va="bottom",
                    fontsize=10,
                    color=blue,
                    fontweight="bold",
                )
            paper(ax, CELLS, text=f"the paper: {CELLS}")
            ax.set_ylim(0, CELLS + 9)
            ax.set_ylabel("cells agreeing")
        elif key == "baseline_success":
            rates = np.array([100 * q["baseline_success"] for q in points])
            ks = [round(q["baseline_success"] * q["seeds"]["baseline"]) for q in points]
            ci = np.array([st.wilson(k, q["seeds"]["baseline"]) for k, q in zip(ks, points)]) * 100
            ax.errorbar(
                x, rates, yerr=[rates - ci[:, 0], ci[:, 1] - rates], capsize=5, label="ours (Wilson 95 %)", **line
            )
            label_points(ax, rates, [f"{k}/{q['seeds']['baseline']}" for k, q in zip(ks, points)])
            paper(ax, 100 * TABLE2[arm]["steps"][2], text=f"paper: {TABLE2[arm]['steps'][2]:.0%}")
            ax.set_ylim(-5, 115)
            ax.set_ylabel("% of seeds")
        elif key == "no_norm_steps":
            m = np.array([np.nan if q[key][0] is None else q[key][0] for q in points]) / 1e3
            s = np.array([np.nan if q[key][1] is None else q[key][1] for q in points]) / 1e3
            ax.errorbar(x, m, yerr=s, **bars)
            for xi, mi, q in zip(x, np.nan_to_num(m), points):
                ax.annotate(
                    f"{q['no_norm_success']:.0%}\nreach 4°",
                    (xi, mi),
                    textcoords="offset points",
                    xytext=(9, -14),
                    ha="left",
                    va="center",
                    fontsize=8.5,
                    color=blue,
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.8),
                )
            pm, ps, prate = TABLE2[arm]["steps"]
            paper(ax, pm / 1e3, ps / 1e3, f"paper: {pm / 1e3:.0f}k ± {ps / 1e3:.0f}k ({prate:.0%} reach 4°)")
            ax.set_ylabel("env steps [thousands]")
            ax.set_ylim(0, max(np.nanmax(m + s) if np.isfinite(m).any() else 0, (pm + ps) / 1e3) * 1.25)
        else:
            metric = "deviation" if key == "baseline_deviation" else "voltage"
            m = np.array([q[key][0] for q in points])
            s = np.array([q[key][1] for q in points])
            ax.errorbar(x, m, yerr=s, **bars)
            pm, ps = TABLE2[arm][metric]
            paper(ax, pm, ps, f"paper: {pm:.2f} ± {ps:.2f}")
            ax.set_ylabel("deviation [°]" if metric == "deviation" else "mean |voltage| [V]")
            ax.set_ylim(0, max(np.max(m + s), pm + ps) * 1.25)
        ax.set_title(title, fontsize=11)
        ax.set_xlabel("motor dead band [V]")
        ax.set_xticks(x)
        ax.set_xticklabels([f"{b:g}" for b in x])
        pad = 0.25 * (np.min(np.diff(x)) if len(x) > 1 else 1.0)
        ax.set_xlim(x.min() - pad, x.max() + pad)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8.5, loc="upper left" if key == "agreement" else "best", ncol=2 if key == "agreement" else 1)
    notes = axes[len(SERIES_PANELS)]
    notes.axis("off")
    notes.text(
        0.0,
        1.0,
        "\n".join(
            [
                "Blue: ours, mean ± std over the seeds",
                "(final deviation and voltage: the last",
                "evaluation after 1M steps; steps to 4°:",
                "over the runs that reached 4°).",
                "Red dashed: the paper's Table 2, its ± std",
                "shaded.",
                "",
                f"Agreement: of Table 2's {CELLS} arrows (9 one-",
                "factor rows x steps, deviation, voltage;",
                "better / worse / neither by the paper's |z| > 1,",
                "an effect size, against the row's reference),",
                "how many ours reproduce (the paper's rule);",
                "black bars: 90 % of resamples of the seeds.",
                "",
                "Studies:",
                *[f"  {q['band']:g} V: {_study_name(q['path'])}" for q in points],
            ]
        ),
        va="top",
        ha="left",
        fontsize=10,
        transform=notes.transAxes,
    )
    fig.suptitle("Table 2 against the motors' dead band", fontsize=13)
    fig.tight_layout()
    atomic_save_figure(fig, path)


def _write_series(series, out_dir, rule: str = "paper", resamples: int = RESAMPLES) -> tuple[Path, Path]:
    """``dead_zone_series.png`` and ``.md`` of ``[(dead band, path)]`` in ``out_dir``."""
    from aero_jax.store.files import atomic_write_text

    points = _series_points(series, rule, resamples)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    png, md = out_dir / "dead_zone_series.png", out_dir / "dead_zone_series.md"
    _plot_series(points, png)
    atomic_write_text(md, _series_markdown(points))
    return png, md


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m aero_jax.analysis.agreement",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("tables", nargs="*", type=Path, help="table.csv files or sweep directories")
    p.add_argument("--out", type=Path, help="also write the markdown here (atomically)")
    p.add_argument("--series", nargs="+", metavar="DEAD_BAND=DIR", help="studies by dead band [V]: the series figure")
    p.add_argument("--out-dir", type=Path, help="where --series writes dead_zone_series.png and .md")
    p.add_argument(
        "--rule",
        default="paper",
        choices=list(RULES),
        help="the steps' z: 'paper' (from one successful run too, as Table 2) or 'strict' (two a side); "
        "both counts are printed",
    )
    p.add_argument(
        "--resamples",
        type=int,
        default=RESAMPLES,
        help="resamples of the seeds for the count's 90 %% range (0: none; needs the study's metrics.npz)",
    )
    args = p.parse_args(argv)
    try:
        if args.series:
            if args.tables or args.out:
                raise ConfigError("--series takes no table arguments and no --out (it writes into --out-dir)")
            if args.out_dir is None:
                raise ConfigError("--series needs --out-dir")
            try:
                png, md = _write_series(_parse_series(args.series), args.out_dir, args.rule, args.resamples)
            except OSError as err:  # #37 item 7: one line, not a traceback
                raise ConfigError(f"--out-dir {args.out_dir}: cannot write there ({err.strerror or err})") from None
            print(Path(md).read_text(), end="")
            print(f"wrote {png} and {md}")
            return 0
        if not args.tables:
            raise ConfigError("give one or more table.csv files or sweep directories (or --series)")
        if args.out_dir is not None:
            raise ConfigError("--out-dir goes with --series")
        if args.resamples < 0:
            raise ConfigError(f"--resamples {args.resamples}: must be >= 0")
        results = [agreement(t, args.rule, args.resamples) for t in args.tables]
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    text = "\n".join(to_markdown(r) for r in results)
    if args.out:
        from aero_jax.store.files import atomic_write_text

        try:
            atomic_write_text(args.out, text)
        except OSError as err:  # #37 item 7: one line, not a traceback
            print(f"error: --out {args.out}: cannot write there ({err.strerror or err})", file=sys.stderr)
            return 2
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
