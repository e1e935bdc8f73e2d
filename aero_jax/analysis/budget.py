"""What to pick for a voltage budget: per budget, the formulation with the lowest deviation whose
mean voltage stays within it, from a search front's rerun at fresh seeds.

    python -m aero_jax.analysis.budget results/reference/tuning/formulation_nominal/best/table.csv \\
        --front results/reference/tuning/formulation_nominal/pareto.csv --budgets 3,4,6,10 \\
        --out results/reference/tuning/formulation_nominal/budget.md

The table is a sweep's ``table.csv`` (the rerun of ``best.toml``: the front's members and the
reference formulations at 10 fresh seeds). Several tables (``best/`` and a ``rerun.toml``'s) are
read together: an arm in both is taken from the first, and each pick is tested against the
reference arm of its own table (the same program).

For each budget ``B`` [V] the pick is the arm whose mean voltage is at most ``B`` with the lowest
mean deviation (ties: the lower voltage, then the name). With ``--metric generalization`` it is
the lowest mean deviation on the 20 random profiles instead (the final policy's): a formulation
that trains on the fixed profile itself, without random targets, can fit that profile better than
it holds other targets. The pick's row gives the deviation and voltage with their 95 % intervals,
the random profiles' deviation, the success count with its Wilson interval, the steps to 4 deg,
and the table's own tests against the arm's reference (Welch or permutation p on the deviation
and the voltage, Fisher's exact p on the success count). A pick whose voltage interval reaches
above ``B`` is marked: its mean keeps the budget, a run may not. Deviation and voltage are each
run's last evaluation on the fixed profile, averaged over the arm's seeds (n seeds, said in the
table).

With ``--against ARM`` (for instance ``new_setting+action_penalty``) each pick, and then every
arm, is also tested against that arm of its table, from the runs' last evaluations in the rerun's
``metrics.npz``: Welch's t (a permutation test below 5 runs a side, as the table's own tests) on
the steps to 4° (over the runs that got there), the deviation and the voltage, Fisher's exact test
on the success counts.

With ``--front`` (the search's ``pareto.csv``, means over the search's 3 seeds) each budget also
names the front member the screening would pick and whether the rerun holds it: a screening, not
a test.

Exit status 0 with the table written, 2 for bad input (a file, column or budget, named).
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import sys
from pathlib import Path

import numpy as np

from aero_jax import stats
from aero_jax.analysis import report_cli
from aero_jax.analysis.compare import read_table
from aero_jax.config import ConfigError
from aero_jax.learner import ppo
from aero_jax.task.evaluation import THRESHOLD_DEG

DEFAULT_BUDGETS = (3.0, 4.0, 6.0, 10.0, 24.0)
"""Mean |voltage| budgets [V]: from a little above the Baseline's 3 V to the supply's 24 V."""


def parse_budgets(text: str) -> tuple[float, ...]:
    """``"3,4,6"`` -> ``(3.0, 4.0, 6.0)``, sorted; a ConfigError naming ``--budgets`` otherwise."""
    try:
        values = sorted({float(s) for s in text.split(",") if s.strip()})
    except ValueError:
        values = []
    if not values or not all(math.isfinite(v) and v > 0 for v in values):
        raise ConfigError(f"--budgets {text!r}: expected positive voltages [V] separated by commas, e.g. 3,4,6,10")
    return tuple(values)


def _f(row: dict, col: str) -> float:
    v = row.get(col)
    return math.nan if v in (None, "") else float(v)


METRICS = ("deviation", "generalization")
"""What a pick minimises: the fixed profile's deviation (the last evaluation) or the random profiles'."""


def pick(table: dict[str, dict], budget: float, metric: str = "deviation") -> dict | None:
    """The arm of ``table`` (``read_table``'s rows) with the lowest mean ``metric`` among those
    whose mean voltage is at most ``budget`` (an arm without that metric is not a candidate); None
    when none is."""
    within = [
        r
        for r in table.values()
        if math.isfinite(_f(r, "voltage_mean"))
        and _f(r, "voltage_mean") <= budget
        and math.isfinite(_f(r, f"{metric}_mean"))
    ]
    if not within:
        return None
    return min(within, key=lambda r: (_f(r, f"{metric}_mean"), _f(r, "voltage_mean"), r["arm"]))


def read_front(path) -> list[dict]:
    """The completed rows of a search's ``pareto.csv`` (trial number, final deviation, voltage,
    steps to 4 deg); a ConfigError naming the file and column otherwise."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise ConfigError(f"--front {path}: cannot read ({getattr(err, 'strerror', None) or err})") from None
    need = ("number", "final_deviation", "voltage")
    if not rows or not set(need) <= set(rows[0]):
        raise ConfigError(f"--front {path}: not a search's pareto.csv (needs the columns {', '.join(need)})")
    out = []
    for i, r in enumerate(rows, start=2):
        if r.get("state", "COMPLETE") != "COMPLETE":
            continue
        steps = r.get("steps_to_4")
        try:
            steps_value = math.nan if steps in (None, "", "never") else float(steps)  # never: no seed got there
        except ValueError:
            raise ConfigError(f"--front {path}: line {i}: steps_to_4 = {steps!r}: a number or never") from None
        try:
            out.append(
                {
                    "number": int(r["number"]),
                    "deviation": float(r["final_deviation"]),
                    "voltage": float(r["voltage"]),
                    "steps": steps_value,
                }
            )
        except ValueError:
            raise ConfigError(f"--front {path}: line {i}: number, final_deviation, voltage: not numbers") from None
    return out


CHECKED = (
    *(f"{m}_ci_{end}" for m in ("deviation", "voltage") for end in ("low", "high")),
    *("p_deviation", "p_voltage", "p_success", "generalization_mean", "generalization_std"),
)
"""The columns beyond :func:`read_table`'s checks that the budget table reads: numbers or empty."""


def _check_numbers(table: dict[str, dict], path) -> None:
    for arm, r in table.items():
        for col in CHECKED:
            try:
                _f(r, col)
            except ValueError:
                raise ConfigError(f"{path}: arm {arm!r}, {col} = {r[col]!r}: not a number") from None


def _trial_of(arm: str) -> int | None:
    m = re.search(r"trial_(\d+)$", arm)
    return int(m.group(1)) if m else None


def _ci(row: dict, col: str, digits: int) -> str:
    lo, hi = _f(row, f"{col}_ci_low"), _f(row, f"{col}_ci_high")
    mean = _f(row, f"{col}_mean")
    if not math.isfinite(mean):
        return "n/a"
    shown = f"{mean:.{digits}f}"
    return shown + (f" [{lo:.{digits}f}, {hi:.{digits}f}]" if math.isfinite(lo) and math.isfinite(hi) else "")


def _success(row: dict) -> str:
    n = int(float(row["seeds"]))
    k = round(float(row["success_rate"]) * n)
    lo, hi = stats.wilson(k, n)
    return f"{k} of {n} [{100 * lo:.0f}, {100 * hi:.0f} %]"


def _steps(row: dict) -> str:
    m = _f(row, "steps_to_4_mean")
    return "never" if not math.isfinite(m) else f"{m:,.0f}"


def _tests(row: dict) -> str:
    ref = row.get("reference") or ""
    if not ref:
        return "(the reference)"
    parts = []
    for what, col in (("deviation", "p_deviation"), ("voltage", "p_voltage"), ("reaches 4°", "p_success")):
        p = _f(row, col)
        test = row.get(f"{col}_test") or ("Fisher" if col == "p_success" else "")
        parts.append(f"{what} {stats.format_p(p)}{f' ({test})' if test and math.isfinite(p) else ''}")
    return f"vs {ref}: " + ", ".join(parts)


def last_evaluations(metrics_path, arms) -> dict[str, dict[str, np.ndarray]]:
    """``{arm: {"deviation", "voltage", "steps", "generalization": (seeds,)}}``: each run's last
    evaluation, the step of its first evaluation at or under 4 deg (NaN: never) and its final
    policy's mean over the random profiles (where the study has them), from a sweep's
    ``metrics.npz`` (the numbers its table's means and tests are of); a ConfigError naming the
    file when it is missing or lacks one of ``arms``."""
    path = Path(metrics_path)
    try:
        with np.load(path) as z:
            names = [str(a) for a in z["arms"]]
            curves, at = np.asarray(z["deviation"], np.float64), np.asarray(z["eval_steps"], np.float64)
            dev, volt = curves[..., -1], np.asarray(z["voltage"][..., -1], np.float64)
            gen = np.asarray(z["generalization"], np.float64).mean(axis=-1) if "generalization" in z.files else None
    except (OSError, KeyError, ValueError) as err:
        why = f"cannot read the runs' evaluations ({err}); --against needs the rerun's metrics.npz"
        raise ConfigError(f"{path}: {why}") from None
    missing = [a for a in arms if a not in names]
    if missing:
        raise ConfigError(f"{path}: no arm {missing[0]!r}; its arms: {', '.join(names)}")
    reach = ppo.steps_to_threshold(np.broadcast_to(at, curves.shape), curves, THRESHOLD_DEG)  # -1: never
    first = np.where(reach >= 0, reach, np.nan)
    out = {}
    for a in arms:
        i = names.index(a)
        out[a] = {"deviation": dev[i], "voltage": volt[i], "steps": first[i]}
        if gen is not None:
            out[a]["generalization"] = gen[i]
    return out


def against_tests(table: dict[str, dict], runs: dict, arm: str, other: str) -> str:
    """``arm`` tested against ``other``: the difference of the mean steps to 4 deg (the runs that
    got there), deviation, voltage and random profiles' deviation (:func:`aero_jax.stats.difference_p`
    of :func:`last_evaluations`), Fisher's p of the successes."""
    if arm == other:
        return "(itself)"
    parts = []
    for what in ("steps", "deviation", "voltage", "generalization"):
        if what not in runs[arm]:
            continue
        p, test = stats.difference_p(runs[arm][what], runs[other][what])  # steps: the runs that got there
        shown = {"generalization": "random profiles", "steps": "steps to 4°"}.get(what, what)
        parts.append(f"{shown} {stats.format_p(p)}{f' ({test})' if test else ''}")
    k = [round(float(table[a]["success_rate"]) * int(float(table[a]["seeds"]))) for a in (arm, other)]
    n = [int(float(table[a]["seeds"])) for a in (arm, other)]
    parts.append(f"reaches 4° {stats.format_p(stats.fisher_p(k[0], n[0], k[1], n[1]))} (Fisher)")
    return ", ".join(parts)


def _mean_std(row: dict, col: str) -> str:
    m, sd = _f(row, f"{col}_mean"), _f(row, f"{col}_std")
    return "n/a" if not math.isfinite(m) else f"{m:.2f} ± {sd:.2f}" if math.isfinite(sd) else f"{m:.2f}"


def to_markdown(
    tables: list[dict[str, dict]],
    budgets,
    front: list[dict] | None,
    source: str,
    against: str | None = None,
    runs=None,
    metric: str = "deviation",
) -> str:
    """The budget table (one row per budget) over the arms of ``tables`` (an arm in several: the
    first table's row), each pick also tested against the arm ``against`` of its own table (its
    runs in ``runs[i]``, :func:`last_evaluations`), then the screening's picks when ``front`` is
    given."""
    table = merge(tables)
    seeds = sorted({int(float(r["seeds"])) for r in table.values()})
    n = " or ".join(str(s) for s in seeds)
    what = "deviation on the fixed profile" if metric == "deviation" else "deviation on the random profiles"
    lines = [
        f"# What to pick for a voltage budget ({source})",
        "",
        f"Per budget: the arm with the lowest mean {what} whose mean voltage is within it. n = {n} seeds",
        "per arm; deviation and voltage are each run's last evaluation on the fixed 80 s profile, as the mean",
        "over the arm's seeds with its 95 % interval (bootstrap); random profiles: the final policy's mean",
        "deviation over 20 random target profiles, mean ± std over the seeds; success: runs that reached 4°",
        "(Wilson 95 %); steps to 4°: the mean over the runs that reached it. The tests are the table's own,",
        "against the arm's reference, two-sided; * marks a pick whose voltage interval reaches above the budget.",
        "",
        "| budget V | pick | deviation ° [95 %] | voltage V [95 %] | random profiles ° | reaches 4° | steps to 4° "
        + "| tests |"
        + (f" vs {against} |" if against else ""),
        "|---|---|---|---|---|---|---|---|" + ("---|" if against else ""),
    ]
    for b in budgets:
        r = pick(table, b, metric)
        if r is None:
            lines.append(f"| {b:g} | none within it | | | | | | |" + (" |" if against else ""))
            continue
        mark = " *" if _f(r, "voltage_ci_high") > b else ""
        lines.append(
            f"| {b:g} | {r['arm']}{mark} | {_ci(r, 'deviation', 2)} | {_ci(r, 'voltage', 2)} | "
            f"{_mean_std(r, 'generalization')} | {_success(r)} | {_steps(r)} | {_tests(r)} |"
            + (f" {against_tests(tables[r['_source']], runs[r['_source']], r['arm'], against)} |" if against else "")
        )
    if against:
        lines += [
            "",
            f"Every arm against {against} (of its own program), whether or not a budget picks it:",
            "",
            f"| arm | deviation ° | voltage V | tests vs {against} |",
            "|---|---|---|---|",
        ]
        for arm, r in table.items():
            tests = against_tests(tables[r["_source"]], runs[r["_source"]], arm, against)
            lines.append(f"| {arm} | {_f(r, 'deviation_mean'):.2f} | {_f(r, 'voltage_mean'):.2f} | {tests} |")
    if front is not None:
        rerun = {_trial_of(a) for a in table} - {None}
        lines += [
            "",
            "The screening's pick per budget: the front member (`pareto.csv`, means over the search's seeds) with",
            "the lowest deviation whose voltage is within the budget; a screening, not a test.",
            "",
            "| budget V | trial | deviation ° | voltage V | steps to 4° | in the rerun |",
            "|---|---|---|---|---|---|",
        ]
        for b in budgets:
            within = [t for t in front if t["voltage"] <= b]
            if not within:
                lines.append(f"| {b:g} | none within it | | | | |")
                continue
            t = min(within, key=lambda t: (t["deviation"], t["voltage"], t["number"]))
            steps = "never" if not math.isfinite(t["steps"]) else f"{t['steps']:,.0f}"
            lines.append(
                f"| {b:g} | {t['number']} | {t['deviation']:.2f} | {t['voltage']:.2f} | {steps} | "
                f"{'yes' if t['number'] in rerun else 'no'} |"
            )
    return "\n".join(lines) + "\n"


def merge(tables: list[dict[str, dict]]) -> dict[str, dict]:
    """``{arm: row}`` over several tables, each row with ``_source`` (its table's index); an arm
    in several tables (the untuned references of two reruns) keeps the first table's row."""
    merged: dict[str, dict] = {}
    for i, t in enumerate(tables):
        for arm, row in t.items():
            merged.setdefault(arm, {**row, "_source": i})
    return merged


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.analysis.budget", description=__doc__.split("\n")[0])
    p.add_argument(
        "tables",
        type=Path,
        nargs="+",
        metavar="table",
        help="the rerun's table.csv (python -m aero_jax.sweep best.toml); several: their arms together",
    )
    p.add_argument("--front", type=Path, help="the search's pareto.csv: also the screening's pick per budget")
    p.add_argument(
        "--budgets",
        default=",".join(f"{b:g}" for b in DEFAULT_BUDGETS),
        help="mean |voltage| budgets [V], comma-separated (default %(default)s)",
    )
    p.add_argument("--against", metavar="ARM", help="also test each pick against this arm of the table")
    p.add_argument(
        "--metric",
        default="deviation",
        help="what a pick minimises: deviation (the fixed profile, default) or generalization (the random profiles)",
    )
    p.add_argument("--out", type=Path, help="also write the markdown here (atomically)")
    args = p.parse_args(argv)

    def build() -> str:
        budgets = parse_budgets(args.budgets)
        if args.metric not in METRICS:
            raise ConfigError(f"--metric {args.metric!r}: expected one of {', '.join(METRICS)}")
        tables = []
        for path in args.tables:
            tables.append(read_table(path))
            _check_numbers(tables[-1], path)
        runs = None
        if args.against is not None:
            runs = []
            for path, table in zip(args.tables, tables):
                if args.against not in table:
                    arms = ", ".join(table)
                    raise ConfigError(f"--against {args.against!r}: not an arm of {path}; its arms: {arms}")
                runs.append(last_evaluations(path.parent / "metrics.npz", list(table)))
        front = read_front(args.front) if args.front else None
        if args.metric == "generalization" and not any(
            math.isfinite(_f(r, "generalization_mean")) for t in tables for r in t.values()
        ):
            raise ConfigError(f"{args.tables[0]}: no generalization_mean column to pick by (--metric generalization)")
        source = ", ".join(str(path.parent) for path in args.tables)
        return to_markdown(tables, budgets, front, source, args.against, runs, args.metric)

    return report_cli.run(build, args.out)


if __name__ == "__main__":
    sys.exit(main())
