"""The paper's Table 2, as published (Schaefer et al.), for side-by-side comparisons.

``steps``: mean and std of the steps to 4 deg over the successful runs (None: n/a) and the
success rate; ``deviation`` [deg] and ``voltage`` [V]: mean and std over 10 seeds after 1M
steps. The obs-only and action-only normalization arms are not in the table (the paper
reports them in words only).
"""

TABLE2 = {
    "baseline": {"steps": (None, None, 0.0), "deviation": (6.88, 1.94), "voltage": (2.81, 0.37)},
    "baseline+norm": {"steps": (63000, 22825, 1.0), "deviation": (2.91, 0.23), "voltage": (8.78, 5.42)},
    "baseline+random_targets": {"steps": (940000, 0, 0.1), "deviation": (6.37, 1.66), "voltage": (2.84, 0.38)},
    "baseline+long_episodes": {"steps": (886667, 26247, 0.3), "deviation": (5.47, 2.04), "voltage": (3.15, 0.79)},
    "baseline+random_initial_pitch": {"steps": (872500, 83179, 0.4), "deviation": (4.80, 1.21), "voltage": (3.37, 0.55)},
    "new_setting": {"steps": (40000, 11832, 1.0), "deviation": (3.05, 0.15), "voltage": (21.47, 2.28)},
    "new_setting-norm": {"steps": (595000, 123119, 0.6), "deviation": (3.72, 1.27), "voltage": (3.84, 0.63)},
    "new_setting-random_targets": {"steps": (42000, 22271, 1.0), "deviation": (2.88, 0.23), "voltage": (10.29, 6.36)},
    "new_setting-long_episodes": {"steps": (35000, 9220, 1.0), "deviation": (2.97, 0.31), "voltage": (13.00, 6.12)},
    "new_setting-random_initial_pitch": {"steps": (34000, 14967, 1.0), "deviation": (3.05, 0.16), "voltage": (21.30, 2.22)},
    "new_setting+action_penalty": {"steps": (26000, 9165, 1.0), "deviation": (3.08, 0.23), "voltage": (4.29, 0.19)},
}
REAL_SYSTEM = {"steps_to_4": 200_000, "deviation": 3.58, "voltage": 3.85}
"""The paper's last row, "New setting with action penalty on real system" (trained on the real
Aero 2 for 250k steps): steps to 4 deg, deviation [deg] and voltage [V] (the hardware run's
``summary.json`` keys). The one home of these numbers: the hardware summary and plots read them here."""


def comparison_markdown(tables) -> str:
    """The paper's Table 2 beside one or more of our runs of it, per arm: steps to 4 deg (success
    rate), deviation and voltage. ``tables`` is a ``table.csv`` path or ``{label: path}``
    (e.g. the default plant and a plant variant); arms missing from the paper show ``-``."""
    import csv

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
            steps(t.get(arm, {}).get("steps_to_4_mean"), t.get(arm, {}).get("steps_to_4_std"),
                  t.get(arm, {}).get("success_rate")) for t in ours.values()]
        for key in ("deviation", "voltage"):
            cells += [ms(*p[key]) if p else "-"] + [
                ms(t.get(arm, {}).get(f"{key}_mean"), t.get(arm, {}).get(f"{key}_std")) for t in ours.values()]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    """``python -m aero_jax.sweep.paper LABEL=TABLE.csv [...]``: the comparison in markdown."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    tables = dict(a.split("=", 1) for a in args)
    print(comparison_markdown(tables), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
