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
REAL_SYSTEM = {"steps": 200000, "deviation": 3.58, "voltage": 3.85}
"""The paper's last row: New setting with action penalty trained on the real Aero 2 (250k steps)."""


def comparison_markdown(table_csv) -> str:
    """Ours next to the paper's, per arm: steps to 4 deg (success), deviation, voltage."""
    import csv

    with open(table_csv) as fh:
        ours = {r["arm"]: r for r in csv.DictReader(fh)}

    def steps(mean, std, rate):
        return f"n/a ({100 * float(rate):.0f}%)" if mean in (None, "") else f"{float(mean):,.0f} ± {float(std):,.0f} ({100 * float(rate):.0f}%)"

    def ms(m, s):
        return "" if m in (None, "") else f"{float(m):.2f} ± {float(s or 0):.2f}"

    lines = ["| arm | steps to 4° (paper) | steps to 4° (ours) | deviation ° (paper) | deviation ° (ours) | voltage V (paper) | voltage V (ours) |",
             "|---|---|---|---|---|---|---|"]
    for arm, r in ours.items():
        if not r.get("reference") and arm not in ("baseline", "new_setting"):
            continue  # reference rows (LQI, twin) are listed separately
        p = TABLE2.get(arm)
        lines.append(
            f"| {arm} | {steps(*p['steps']) if p else '-'} | {steps(r['steps_to_4_mean'], r['steps_to_4_std'], r['success_rate'])} | "
            f"{ms(*p['deviation']) if p else '-'} | {ms(r['deviation_mean'], r['deviation_std'])} | "
            f"{ms(*p['voltage']) if p else '-'} | {ms(r['voltage_mean'], r['voltage_std'])} |")
    return "\n".join(lines) + "\n"
