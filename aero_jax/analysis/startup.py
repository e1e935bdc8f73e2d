"""A search's random start-up trials read as a designed experiment: each knob against the outcomes.

    python -m aero_jax.analysis.startup results/reference/tuning/formulation_nominal \\
        --out results/reference/tuning/formulation_nominal/startup.md

Optuna's importances (``importances.json``) rank the knobs by how the search's best trials differ
from all its trials, and after its start-up the sampler draws mostly where it already found good
trials: a knob it settled early (action normalization, say) looks unimportant because nearly every
later trial has the same value. The first ``startup_trials`` trials (TPE's random start-up, from
the search's ``search.json``, or ``--trials``) were drawn independently of any result, so there
each knob's values are a randomised comparison, the other knobs varying at random around them.

For a bool knob: per value, the trials whose every seed reached 4° (k of n trials, Wilson 95 %)
with Fisher's exact p between the two values, and the trials' final deviation and voltage (each
trial's mean over its seeds, then the mean over the trials with a 95 % bootstrap interval) with
Welch's p (a permutation test below 5 trials a side). For a numeric knob: Spearman's rank
correlation with the final deviation and with the voltage, and its p. The unit is the trial, not
the run: a trial's seeds share its knobs. p values are two-sided and not adjusted for the number
of knobs.

Exit status 0 with the table written, 2 for bad input (the directory, a column, ``--trials``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np

from aero_jax import stats
from aero_jax.analysis import report_cli
from aero_jax.config import ConfigError


def read_trials(out: Path) -> list[dict]:
    """The rows of ``out/trials.csv``, by trial number; a ConfigError naming the file otherwise."""
    path = Path(out) / "trials.csv"
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise ConfigError(
            f"{path}: cannot read ({getattr(err, 'strerror', None) or err}); is {out} a search?"
        ) from None
    need = {"number", "state", "final_deviation", "voltage", "success_rate"}
    if not rows or not need <= set(rows[0]):
        raise ConfigError(f"{path}: not a search's trials.csv (needs the columns {', '.join(sorted(need))})")
    try:
        return sorted(rows, key=lambda r: int(r["number"]))
    except ValueError:
        raise ConfigError(f"{path}: a trial number that is not a whole number") from None


def startup_count(out: Path) -> int:
    """``startup_trials`` from the search's ``search.json``."""
    path = Path(out) / "search.json"
    try:
        n = json.loads(path.read_text())["spec"]["search"]["startup_trials"]
    except (OSError, ValueError, KeyError, TypeError):
        raise ConfigError(f"{path}: no [search] startup_trials recorded; give --trials N") from None
    return int(n)


def _floats(rows: list[dict], col: str) -> np.ndarray:
    return np.asarray([float(r[col]) for r in rows], dtype=np.float64)


def compare_knobs(rows: list[dict]) -> tuple[list[dict], list[dict]]:
    """``(bools, numbers)``: per bool knob (``param_*`` holding True/False) both values' trial
    counts, full-success counts, deviation and voltage, with Fisher's and the difference test's p;
    per numeric knob Spearman's rho and p with the deviation and the voltage."""
    from scipy.stats import spearmanr

    bools, numbers = [], []
    knobs = [c for c in rows[0] if c.startswith("param_")]
    dev, volt = _floats(rows, "final_deviation"), _floats(rows, "voltage")
    full = np.asarray([float(r["success_rate"]) == 1.0 for r in rows])
    for col in knobs:
        values = [r[col] for r in rows]
        name = col[len("param_") :]
        if set(values) <= {"True", "False"}:
            on = np.asarray([v == "True" for v in values])
            if on.all() or not on.any():
                continue  # one value only: nothing to compare
            row = {"knob": name}
            for label, mask in (("true", on), ("false", ~on)):
                row[f"{label}_n"] = int(mask.sum())
                row[f"{label}_full"] = int(full[mask].sum())
                row[f"{label}_deviation"] = float(dev[mask].mean())
                row[f"{label}_deviation_ci"] = stats.bootstrap_ci(dev[mask])
                row[f"{label}_voltage"] = float(volt[mask].mean())
            row["p_full"] = stats.fisher_p(row["true_full"], row["true_n"], row["false_full"], row["false_n"])
            row["p_deviation"], row["deviation_test"] = stats.difference_p(dev[on], dev[~on])
            row["p_voltage"], row["voltage_test"] = stats.difference_p(volt[on], volt[~on])
            bools.append(row)
            continue
        try:
            x = np.asarray([float(v) for v in values], dtype=np.float64)
        except ValueError:
            continue  # a categorical knob of other values: not read here
        if np.ptp(x) == 0:
            continue
        row = {"knob": name}
        for what, y in (("deviation", dev), ("voltage", volt)):
            rho, p = spearmanr(x, y)
            row[f"rho_{what}"], row[f"p_{what}"] = float(rho), float(p)
        numbers.append(row)
    return bools, numbers


def later_choices(rows: list[dict], n: int) -> dict[str, tuple[int, int]]:
    """``{knob: (trials with it true, trials)}`` among the completed trials after the first ``n``:
    where the sampler went once it had results (a knob it settled has one value there)."""
    later = [r for r in rows if int(r["number"]) >= n and r["state"] == "COMPLETE"]
    out = {}
    for col in (c for c in (rows[0] if rows else {}) if c.startswith("param_")):
        values = [r[col] for r in later]
        if later and set(values) <= {"True", "False"}:
            out[col[len("param_") :]] = (sum(v == "True" for v in values), len(values))
    return out


def to_markdown(out: Path, n: int, bools: list[dict], numbers: list[dict], later: dict | None = None) -> str:
    lines = [
        f"# The random start-up trials of {out} as a designed experiment",
        "",
        f"n = {n} trials (the sampler's random start-up: drawn before any result was known); the unit is",
        "the trial (the mean over its seeds); deviation and voltage at each run's last evaluation on the",
        "fixed profile. Full success: every seed of the trial reached 4°. p: two-sided, not adjusted for",
        "the number of knobs (F Fisher's exact on the trials; W Welch's t; perm a permutation test).",
        "",
        "| knob | value | trials | full success [Wilson 95 %] | p | deviation ° [95 %] | p | voltage V | p |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in bools:
        for label in ("true", "false"):
            k, m = r[f"{label}_full"], r[f"{label}_n"]
            lo, hi = stats.wilson(k, m)
            lo_d, hi_d = r[f"{label}_deviation_ci"]
            first = label == "true"
            lines.append(
                f"| {r['knob'] if first else ''} | {label} | {m} | {k} of {m} [{100 * lo:.0f}, {100 * hi:.0f} %] | "
                f"{_p(r['p_full'], 'F') if first else ''} | {r[f'{label}_deviation']:.2f} [{lo_d:.2f}, {hi_d:.2f}] | "
                f"{_p(r['p_deviation'], r['deviation_test']) if first else ''} | {r[f'{label}_voltage']:.2f} | "
                f"{_p(r['p_voltage'], r['voltage_test']) if first else ''} |"
            )
    if later:
        lines += [
            "",
            "After the start-up the sampler chose: "
            + "; ".join(f"{k} true in {t} of {m} trials" for k, (t, m) in later.items())
            + " (where it went with the results so far, which Optuna's importances cannot show as a difference).",
        ]
    if numbers:
        lines += [
            "",
            "Numeric knobs: Spearman's rank correlation over the same trials (positive: a larger value goes",
            "with a larger deviation, or voltage).",
            "",
            "| knob | rho, deviation | p | rho, voltage | p |",
            "|---|---|---|---|---|",
        ]
        for r in numbers:
            lines.append(
                f"| {r['knob']} | {r['rho_deviation']:+.2f} | {_p(r['p_deviation'], '')} | "
                f"{r['rho_voltage']:+.2f} | {_p(r['p_voltage'], '')} |"
            )
    return "\n".join(lines) + "\n"


def _p(p: float, test: str) -> str:
    shown = stats.format_p(p).replace("p = ", "").replace("p ", "")
    short = {"Welch": "W", "permutation": "perm"}.get(test, test)
    return f"{shown} {short}".strip() if math.isfinite(p) else "n/a"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.analysis.startup", description=__doc__.split("\n")[0])
    p.add_argument("search", type=Path, help="a search's directory (python -m aero_jax.tune's --out)")
    p.add_argument("--trials", type=int, help="how many first trials were random (default: startup_trials)")
    p.add_argument("--out", type=Path, help="also write the markdown here (atomically)")
    args = p.parse_args(argv)

    def build() -> str:
        rows = read_trials(args.search)
        n = args.trials if args.trials is not None else startup_count(args.search)
        if n < 4:
            raise ConfigError(f"--trials {n}: at least 4 start-up trials are needed to compare anything")
        first = [r for r in rows if int(r["number"]) < n]
        if len(first) < n or any(r["state"] != "COMPLETE" for r in first):
            done = sum(r["state"] == "COMPLETE" for r in first)
            raise ConfigError(
                f"{args.search}: {done} of the first {n} trials are complete; wait for them or give --trials"
            )
        bools, numbers = compare_knobs(first)
        return to_markdown(args.search, n, bools, numbers, later_choices(rows, n))

    return report_cli.run(build, args.out)


if __name__ == "__main__":
    sys.exit(main())
