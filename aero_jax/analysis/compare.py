"""Two runs of the same arms side by side, with the paper's z per metric and arm.

    python -m aero_jax.analysis.compare results/reference/ablations/table.csv \\
        results/ablations_bf16/table.csv --out results/ablations_bf16/vs_f32.md

The first table is the reference (for example the committed f32 study), the second the
candidate (the same arms under another setting: ``--set precision=bf16``, another plant,
another machine). For each arm in both: steps to 4 deg (success rate), deviation [deg],
voltage [V] and, where both tables have it, the deviation on the random profiles, each as
``mean +- std`` of both and ``z = (candidate - reference) / sqrt(s_c^2 + s_r^2)``
(:func:`aero_jax.sweep.report.z_score`). The steps' z needs two successful runs on each side
(a spread from one run is no spread): otherwise "n/a", as the paper prints it.

Exit status: 0 when every finite |z| is below ``--max-z`` (default 1, "the same within the
seeds' spread"), 1 when one is not (the table says which), 2 for bad input. A candidate that
reaches 4 deg in a different share of runs is listed but decides nothing by itself: the
success rates are counts of 10 and have no z in the paper.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

from aero_jax.config import ConfigError
from aero_jax.store.files import atomic_write_text
from aero_jax.sweep.report import MIN_SUCCESSES_FOR_Z, z_score

METRICS = [("steps", "steps to 4°", "steps_to_4"), ("deviation", "deviation °", "deviation"),
           ("voltage", "voltage V", "voltage"), ("generalization", "random profiles °", "generalization")]
"""(key, column title, table.csv column prefix) of the compared metrics."""


def read_table(path) -> dict[str, dict]:
    """``{arm: row}`` of a sweep's ``table.csv`` (reference rows without a success rate left out).

    Every number a comparison reads must be finite (or the cell empty, where the table means
    "n/a"), every arm appear once: anything else is a :class:`ConfigError` naming the file, row
    and column."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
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
        out[r["arm"]] = r
    return out


def _num(v):
    return None if v in (None, "") else float(v)


def compare(reference: dict[str, dict], candidate: dict[str, dict]) -> list[dict]:
    """Per arm in both tables (the reference's order): for each metric ``(ref mean, ref std,
    cand mean, cand std, z)``, z NaN where undefined; plus both success rates and seeds."""
    out = []
    for arm, r in reference.items():
        c = candidate.get(arm)
        if c is None:
            continue
        row = {"arm": arm, "seeds": (int(float(r["seeds"])), int(float(c["seeds"]))),
               "success": (float(r["success_rate"]), float(c["success_rate"]))}
        for key, _, col in METRICS:
            rm, rs = _num(r.get(f"{col}_mean")), _num(r.get(f"{col}_std"))
            cm, cs = _num(c.get(f"{col}_mean")), _num(c.get(f"{col}_std"))
            if rm is None and cm is None:
                continue
            z = z_score(cm, cs, rm, rs)
            if key == "steps":
                successes = [s * n for s, n in zip(row["success"], row["seeds"])]
                if min(successes) < MIN_SUCCESSES_FOR_Z - 0.5:
                    z = math.nan
            row[key] = (rm, rs, cm, cs, z)
        out.append(row)
    if not out:
        raise ConfigError("the two tables have no arm in common")
    return out


def _ms(m, s, steps=False):
    if m is None:
        return "n/a"
    return f"{m:,.0f} ± {s or 0:,.0f}" if steps else f"{m:.2f} ± {s or 0:.2f}"


def worst_z(rows: list[dict]) -> tuple[float, str]:
    """The largest finite |z| and where (``arm: metric``); (0, "") if none is finite."""
    best = (0.0, "")
    for row in rows:
        for key, _, _ in METRICS:
            if key in row and math.isfinite(row[key][4]) and abs(row[key][4]) > best[0]:
                best = (abs(row[key][4]), f"{row['arm']}: {key}")
    return best


def to_markdown(rows: list[dict], labels=("reference", "candidate"), max_z: float = 1.0) -> str:
    """The comparison table; a z at or above ``max_z`` in bold."""
    keys = [m for m in METRICS if any(m[0] in r for r in rows)]
    head = ["arm", "seeds", "success"] + [f"{title} ({lab})" for _, title, _ in keys for lab in (*labels, "z")]
    lines = [f"Reference: {labels[0]}; candidate: {labels[1]}; z = (candidate - reference) / "
             f"sqrt(s_c² + s_r²), n/a where undefined.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [row["arm"], "{} / {}".format(*row["seeds"]),
                 "{:.0%} / {:.0%}".format(*row["success"])]
        for key, _, _ in keys:
            rm, rs, cm, cs, z = row.get(key, (None, None, None, None, math.nan))
            zt = "n/a" if not math.isfinite(z) else (f"**{z:+.2f}**" if abs(z) >= max_z else f"{z:+.2f}")
            cells += [_ms(rm, rs, key == "steps"), _ms(cm, cs, key == "steps"), zt]
        lines.append("| " + " | ".join(cells) + " |")
    z, where = worst_z(rows)
    verdict = (f"All |z| < {max_z:g} (largest {z:.2f}, {where})." if z < max_z
               else f"|z| >= {max_z:g} at least once (largest {z:.2f}, {where}).")
    return "\n".join(lines + ["", verdict]) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.analysis.compare", description=__doc__.split("\n")[0])
    p.add_argument("reference", type=Path, help="the reference run's table.csv")
    p.add_argument("candidate", type=Path, help="the candidate run's table.csv (the same arms)")
    p.add_argument("--labels", default="reference,candidate", help="two comma-separated column labels")
    p.add_argument("--max-z", type=float, default=1.0, help="largest |z| that counts as the same (default 1)")
    p.add_argument("--out", type=Path, help="also write the markdown here (atomically)")
    args = p.parse_args(argv)
    labels = tuple(s.strip() for s in args.labels.split(","))
    try:
        if len(labels) != 2 or not all(labels):
            raise ConfigError(f"--labels {args.labels!r}: expected two labels, e.g. f32,bf16")
        if not (math.isfinite(args.max_z) and args.max_z > 0):
            raise ConfigError(f"--max-z {args.max_z}: expected a positive number")
        rows = compare(read_table(args.reference), read_table(args.candidate))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    text = to_markdown(rows, labels, args.max_z)
    if args.out:
        try:
            atomic_write_text(args.out, text)
        except OSError as err:
            print(f"error: --out {args.out}: {err.strerror or err}", file=sys.stderr)
            return 2
    print(text, end="")
    return 0 if worst_z(rows)[0] < args.max_z else 1


if __name__ == "__main__":
    raise SystemExit(main())
