"""Two runs of the same arms side by side, with the paper's z per metric and arm.

    python -m aero_jax.analysis.compare results/reference/ablations/table.csv \\
        results/ablations_bf16/table.csv --out results/ablations_bf16/vs_f32.md

The first table is the reference (for example the committed f32 study), the second the
candidate (the same arms under another setting: ``--set precision=bf16``, another plant,
another machine). For each arm in both: steps to 4 deg (success rate), deviation [deg],
voltage [V] and, where both tables have it, the deviation on the random profiles, each as
``mean +- std`` of both, ``z = (candidate - reference) / sqrt(s_c^2 + s_r^2)``
(:func:`aero_jax.sweep.report.z_score`, the paper's effect size) and, beside it, the two-sided p
of Welch's t test computed from the two means, stds and seed counts (a test: it depends on the
number of seeds, z does not). The steps' z needs two successful runs on each side here (the
strict rule: a spread from one run is no spread, and the verdict reads it as one): otherwise
"n/a". The success rates are compared by Fisher's exact test on the counts (k of n).

Exit status 0 ("the same within the seeds' spread") only when every arm is in both tables, every
metric both have gives a finite |z| below ``--max-z`` (default 1) or the same constant on both
sides, and no success rate differs at ``p < --alpha`` (default 0.05); else 1, with the reasons
under the table (a z at or above the bound, a difference without a z (zero spreads), a success
rate, an arm in one table only). 2 for bad input.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

from aero_jax import stats
from aero_jax.config import ConfigError
from aero_jax.store.files import atomic_write_text
from aero_jax.sweep.report import STRICT_MIN_SUCCESSES, z_score

METRICS = [
    ("steps", "steps to 4°", "steps_to_4"),
    ("deviation", "deviation °", "deviation"),
    ("voltage", "voltage V", "voltage"),
    ("generalization", "random profiles °", "generalization"),
]
"""(key, column title, table.csv column prefix) of the compared metrics."""


def read_table(path) -> dict[str, dict]:
    """``{arm: row}`` of a sweep's ``table.csv`` (reference rows without a success rate left out).

    Every number a comparison reads must be finite (or the cell empty, where the table means
    "n/a"), every arm appear once: anything else is a :class:`ConfigError` naming the file, row
    and column."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:  # -sig: a spreadsheet's byte-order mark
            rows = list(csv.DictReader(fh))
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start}); not a table.csv") from None
    except (OSError, csv.Error) as err:
        raise ConfigError(f"{path}: cannot read ({getattr(err, 'strerror', None) or err})") from None
    need = {"arm", "seeds", "success_rate", "deviation_mean", "deviation_std"}
    if not rows or not need <= set(rows[0]):
        raise ConfigError(f"{path}: not a sweep table.csv (needs the columns {', '.join(sorted(need))})")
    out = {}
    numeric = ["seeds", "success_rate", *(f"{col}_{k}" for _, _, col in METRICS for k in ("mean", "std"))]
    for i, r in enumerate(rows, start=2):  # line 1 is the header
        if r.get("success_rate") in (None, ""):
            continue
        if r["arm"] in out:
            raise ConfigError(f"{path}: line {i}: arm {r['arm']!r} appears twice")
        for col in numeric:
            v = r.get(col)
            if v in (None, "") and col not in ("seeds", "success_rate", "deviation_mean", "deviation_std"):
                continue
            try:
                x = float(v)
            except (TypeError, ValueError):
                raise ConfigError(f"{path}: line {i}, {col} = {v!r}: not a number") from None
            if not math.isfinite(x):
                raise ConfigError(f"{path}: line {i}, {col} = {v!r}: not a finite number")
            if x < 0 and (col.endswith("_std") or col == "seeds"):
                raise ConfigError(f"{path}: line {i}, {col} = {v!r}: must be >= 0")
        n = float(r["seeds"])
        if n < 1 or n != int(n) or not 0 <= float(r["success_rate"]) <= 1:
            raise ConfigError(
                f"{path}: line {i}: seeds {r['seeds']!r} and success_rate {r['success_rate']!r}: "
                f"expected a positive whole number of seeds and a rate in [0, 1]"
            )
        out[r["arm"]] = r
    return out


def _num(v):
    return None if v in (None, "") else float(v)


def _welch_from_stats(rm, rs, nr, cm, cs, nc) -> float:
    """Two-sided p of Welch's t from two means and population stds over ``nr`` and ``nc`` runs
    (the tables' std is the population one: the sample std is s sqrt(n / (n - 1))); NaN with
    fewer than two runs a side or no spread on either."""
    if None in (rm, rs, cm, cs) or min(nr, nc) < 2 or (rs == 0 and cs == 0):
        return math.nan
    from scipy.stats import ttest_ind_from_stats

    return float(
        ttest_ind_from_stats(
            cm, cs * math.sqrt(nc / (nc - 1)), nc, rm, rs * math.sqrt(nr / (nr - 1)), nr, equal_var=False
        ).pvalue
    )


def compare(reference: dict[str, dict], candidate: dict[str, dict]) -> list[dict]:
    """Per arm in both tables (the reference's order): for each metric ``(ref mean, ref std,
    cand mean, cand std, z, p)``, z and p NaN where undefined; both success rates, success
    counts, seeds and Fisher's p of the success counts."""
    out = []
    for arm, r in reference.items():
        c = candidate.get(arm)
        if c is None:
            continue
        seeds = (int(float(r["seeds"])), int(float(c["seeds"])))
        success = (float(r["success_rate"]), float(c["success_rate"]))
        k = tuple(round(s * n) for s, n in zip(success, seeds))
        row = {
            "arm": arm,
            "seeds": seeds,
            "success": success,
            "successes": k,
            "p_success": stats.fisher_p(k[1], seeds[1], k[0], seeds[0]),
        }
        for key, _, col in METRICS:
            rm, rs = _num(r.get(f"{col}_mean")), _num(r.get(f"{col}_std"))
            cm, cs = _num(c.get(f"{col}_mean")), _num(c.get(f"{col}_std"))
            if rm is None and cm is None:
                continue
            z = z_score(cm, cs, rm, rs)
            n_r, n_c = k if key == "steps" else seeds
            if key == "steps" and min(k) < STRICT_MIN_SUCCESSES:
                z = math.nan
            row[key] = (rm, rs, cm, cs, z, _welch_from_stats(rm, rs, n_r, cm, cs, n_c))
        out.append(row)
    if not out:
        raise ConfigError("the two tables have no arm in common")
    return out


def _ms(m, s, steps=False):
    if m is None:
        return "n/a"
    return f"{m:,.0f} ± {s or 0:,.0f}" if steps else f"{m:.2f} ± {s or 0:.2f}"


def _worst_z(rows: list[dict]) -> tuple[float, str]:
    """The largest finite |z| and where (``arm: metric``); (0, "") if none is finite."""
    best = (0.0, "")
    for row in rows:
        for key, _, _ in METRICS:
            if key in row and math.isfinite(row[key][4]) and abs(row[key][4]) > best[0]:
                best = (abs(row[key][4]), f"{row['arm']}: {key}")
    return best


def reasons(
    rows: list[dict], max_z: float = 1.0, alpha: float = 0.05, missing: tuple[list[str], list[str]] = ([], [])
) -> list[str]:
    """Why the two runs are not the same (empty: they are): a |z| at or above ``max_z``; a
    metric whose means differ where no z exists (zero spreads, or one side without a value);
    a success rate that differs at ``p < alpha`` (Fisher); an arm in one table only."""
    out = []
    for row in rows:
        for key, _, _ in METRICS:
            if key not in row:
                continue
            rm, rs, cm, cs, z, _ = row[key]
            if math.isfinite(z):
                if abs(z) >= max_z:
                    out.append(f"{row['arm']}: {key} |z| = {abs(z):.2f} >= {max_z:g}")
            elif key == "steps" and min(row["successes"]) < STRICT_MIN_SUCCESSES:
                continue  # too few successes for a z: the success counts decide (Fisher, below)
            elif rm is None or cm is None:
                out.append(f"{row['arm']}: {key} given on one side only")
            elif rm != cm or (rs or 0) != (cs or 0):
                out.append(f"{row['arm']}: {key} {rm:g} against {cm:g} with no spread to compare them by (z undefined)")
        if math.isfinite(row["p_success"]) and row["p_success"] < alpha:
            out.append(
                f"{row['arm']}: reached 4° in {row['successes'][0]} of {row['seeds'][0]} against "
                f"{row['successes'][1]} of {row['seeds'][1]} (Fisher p = {row['p_success']:.2g} < {alpha:g})"
            )
    only_ref, only_cand = missing
    if only_ref:
        out.append(f"in the reference only: {', '.join(only_ref)}")
    if only_cand:
        out.append(f"in the candidate only: {', '.join(only_cand)}")
    return out


def to_markdown(
    rows: list[dict],
    labels=("reference", "candidate"),
    max_z: float = 1.0,
    alpha: float = 0.05,
    missing: tuple[list[str], list[str]] | None = ([], []),
) -> str:
    """The comparison table; a z at or above ``max_z`` in bold; the verdict and its reasons
    (``missing`` None: only the common arms were compared, as ``--common-only`` asks)."""
    keys = [m for m in METRICS if any(m[0] in r for r in rows)]
    head = ["arm", "seeds", "reached 4° (k of n)", "p"] + [
        f"{title} ({lab})" for _, title, _ in keys for lab in (*labels, "z", "p")
    ]
    lines = [
        f"Reference: {labels[0]}; candidate: {labels[1]}. Mean ± std (population) over the seeds; "
        "z = (candidate - reference) / sqrt(s_c² + s_r²), the paper's effect size (n/a where undefined; "
        "the steps' z needs two successful runs a side); p: two-sided, Welch's t from the means, stds and "
        "seed counts (Fisher's exact for reached 4°), not adjusted for the many comparisons.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for row in rows:
        cells = [
            row["arm"],
            "{} / {}".format(*row["seeds"]),
            "{} of {} / {} of {}".format(row["successes"][0], row["seeds"][0], row["successes"][1], row["seeds"][1]),
            _p(row["p_success"]),
        ]
        for key, _, _ in keys:
            rm, rs, cm, cs, z, pv = row.get(key, (None, None, None, None, math.nan, math.nan))
            zt = "n/a" if not math.isfinite(z) else (f"**{z:+.2f}**" if abs(z) >= max_z else f"{z:+.2f}")
            cells += [_ms(rm, rs, key == "steps"), _ms(cm, cs, key == "steps"), zt, _p(pv)]
        lines.append("| " + " | ".join(cells) + " |")
    why = reasons(rows, max_z, alpha, missing or ([], []))
    z, where = _worst_z(rows)
    arms = "the arms both tables hold compared (--common-only)" if missing is None else "every arm in both"
    if not why:
        verdict = [
            f"The same within the seeds' spread: every |z| < {max_z:g} (largest {z:.2f}"
            + (f", {where}" if where else "")
            + f"), no success rate differs at p < {alpha:g}, {arms}."
        ]
    else:
        verdict = [f"Not shown to be the same ({len(why)} reason{'s' if len(why) != 1 else ''}):"] + [
            f"- {w}" for w in why
        ]
    return "\n".join(lines + [""] + verdict) + "\n"


def _p(p) -> str:
    if p is None or not math.isfinite(p):
        return "n/a"
    return "<0.001" if p < 0.001 else f"{p:.2g}" if p < 0.1 else f"{p:.2f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.analysis.compare", description=__doc__.split("\n")[0])
    p.add_argument("reference", type=Path, help="the reference run's table.csv")
    p.add_argument("candidate", type=Path, help="the candidate run's table.csv (the same arms)")
    p.add_argument("--labels", default="reference,candidate", help="two comma-separated column labels")
    p.add_argument("--max-z", type=float, default=1.0, help="largest |z| that counts as the same (default 1)")
    p.add_argument(
        "--alpha",
        type=float,
        default=0.05,
        help="a success rate differs when Fisher's exact test gives p below this (default 0.05)",
    )
    p.add_argument(
        "--common-only",
        action="store_true",
        help="compare the arms both tables hold; without it an arm in one table only fails the verdict",
    )
    p.add_argument("--out", type=Path, help="also write the markdown here (atomically)")
    args = p.parse_args(argv)
    labels = tuple(s.strip() for s in args.labels.split(","))
    try:
        if len(labels) != 2 or not all(labels):
            raise ConfigError(f"--labels {args.labels!r}: expected two labels, e.g. f32,bf16")
        if not (math.isfinite(args.max_z) and args.max_z > 0):
            raise ConfigError(f"--max-z {args.max_z}: expected a positive number")
        if not 0 < args.alpha < 1:
            raise ConfigError(f"--alpha {args.alpha}: expected a number between 0 and 1")
        ref, cand = read_table(args.reference), read_table(args.candidate)
        rows = compare(ref, cand)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    missing = None if args.common_only else ([a for a in ref if a not in cand], [a for a in cand if a not in ref])
    text = to_markdown(rows, labels, args.max_z, args.alpha, missing)
    if args.out:
        try:
            atomic_write_text(args.out, text)
        except OSError as err:
            print(f"error: --out {args.out}: {err.strerror or err}", file=sys.stderr)
            return 2
    print(text, end="")
    return 1 if reasons(rows, args.max_z, args.alpha, missing or ([], [])) else 0


if __name__ == "__main__":
    raise SystemExit(main())
