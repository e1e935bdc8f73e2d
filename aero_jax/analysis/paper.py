"""``python -m aero_jax.analysis.paper LABEL=TABLE.csv [...]``: the paper's Table 2 beside ours.

The paper's numbers are data in :mod:`aero_jax.task.paper`.
"""

import csv
import sys

from aero_jax.task.paper import TABLE2


def _comparison_markdown(tables) -> str:
    """The paper's Table 2 beside one or more of our runs of it, per arm: steps to 4 deg (success
    rate), deviation and voltage. ``tables`` is a ``table.csv`` path or ``{label: path}``
    (e.g. the default plant and a plant variant); arms missing from the paper show ``-``."""
    if not isinstance(tables, dict):
        tables = {"ours": tables}
    ours = {}
    for label, path in tables.items():
        with open(path) as fh:
            ours[label] = {r["arm"]: r for r in csv.DictReader(fh)}
    first = next(iter(ours.values()))

    def steps(mean, std, rate):
        if rate in (None, ""):
            return "-"
        pct = f"({100 * float(rate):.0f}%)"
        return f"n/a {pct}" if mean in (None, "") else f"{float(mean):,.0f} ± {float(std or 0):,.0f} {pct}"

    def ms(m, s):
        return "-" if m in (None, "") else f"{float(m):.2f} ± {float(s or 0):.2f}"

    labels = ["paper", *ours]
    head = ["arm"] + [f"{what} ({label})" for what in ("steps to 4°", "deviation °", "voltage V") for label in labels]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for arm, row in first.items():
        if row.get("success_rate") in (None, ""):
            continue  # reference rows (LQI, twin) are not Table 2's arms
        p = TABLE2.get(arm)
        cells = [arm]
        cells += [steps(*p["steps"]) if p else "-"] + [
            steps(
                t.get(arm, {}).get("steps_to_4_mean"),
                t.get(arm, {}).get("steps_to_4_std"),
                t.get(arm, {}).get("success_rate"),
            )
            for t in ours.values()
        ]
        for key in ("deviation", "voltage"):
            cells += [ms(*p[key]) if p else "-"] + [
                ms(t.get(arm, {}).get(f"{key}_mean"), t.get(arm, {}).get(f"{key}_std")) for t in ours.values()
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    """``python -m aero_jax.analysis.paper LABEL=TABLE.csv [...]``: the comparison in markdown."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m aero_jax.analysis.paper", description=__doc__.split("\n\n")[0])
    p.add_argument("tables", nargs="+", metavar="LABEL=TABLE.csv", help="one of our runs' table.csv, labelled")
    args = p.parse_args(argv)
    bad = [t for t in args.tables if "=" not in t]
    if bad:
        print(f"error: {bad[0]!r}: expected LABEL=TABLE.csv", file=sys.stderr)
        return 2
    try:
        print(_comparison_markdown(dict(a.split("=", 1) for a in args.tables)), end="")
    except (OSError, KeyError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
