"""The paper's published results (Schaefer et al.), as data: Table 2 and its real-system row.

``TABLE2[arm]``: ``steps``: mean and std of the steps to 4 deg over the successful runs (None:
n/a) and the success rate; ``deviation`` [deg] and ``voltage`` [V]: mean and std over 10 seeds
after 1M steps. The obs-only and action-only normalization arms are not in the table (the paper
reports them in words only).
"""

TABLE2 = {
    "baseline": {"steps": (None, None, 0.0), "deviation": (6.88, 1.94), "voltage": (2.81, 0.37)},
    "baseline+norm": {"steps": (63000, 22825, 1.0), "deviation": (2.91, 0.23), "voltage": (8.78, 5.42)},
    "baseline+random_targets": {"steps": (940000, 0, 0.1), "deviation": (6.37, 1.66), "voltage": (2.84, 0.38)},
    "baseline+long_episodes": {"steps": (886667, 26247, 0.3), "deviation": (5.47, 2.04), "voltage": (3.15, 0.79)},
    "baseline+random_initial_pitch": {
        "steps": (872500, 83179, 0.4),
        "deviation": (4.80, 1.21),
        "voltage": (3.37, 0.55),
    },
    "new_setting": {"steps": (40000, 11832, 1.0), "deviation": (3.05, 0.15), "voltage": (21.47, 2.28)},
    "new_setting-norm": {"steps": (595000, 123119, 0.6), "deviation": (3.72, 1.27), "voltage": (3.84, 0.63)},
    "new_setting-random_targets": {"steps": (42000, 22271, 1.0), "deviation": (2.88, 0.23), "voltage": (10.29, 6.36)},
    "new_setting-long_episodes": {"steps": (35000, 9220, 1.0), "deviation": (2.97, 0.31), "voltage": (13.00, 6.12)},
    "new_setting-random_initial_pitch": {
        "steps": (34000, 14967, 1.0),
        "deviation": (3.05, 0.16),
        "voltage": (21.30, 2.22),
    },
    "new_setting+action_penalty": {"steps": (26000, 9165, 1.0), "deviation": (3.08, 0.23), "voltage": (4.29, 0.19)},
}
REAL_SYSTEM = {"steps_to_4": 200_000, "deviation": 3.58, "voltage": 3.85}
"""The paper's last row, "New setting with action penalty on real system" (trained on the real
Aero 2 for 250k steps): steps to 4 deg, deviation [deg] and voltage [V] (the hardware run's
``summary.json`` keys). The one home of these numbers: the hardware summary and plots read them here."""

TABLE2_ARROWS = {
    "baseline+norm": {"steps": "up", "deviation": "up", "voltage": "down"},
    "baseline+random_targets": {"steps": "up", "deviation": "neutral", "voltage": "neutral"},
    "baseline+long_episodes": {"steps": "up", "deviation": "neutral", "voltage": "neutral"},
    "baseline+random_initial_pitch": {"steps": "up", "deviation": "neutral", "voltage": "neutral"},
    "new_setting-norm": {"steps": "down", "deviation": "neutral", "voltage": "up"},
    "new_setting-random_targets": {"steps": "neutral", "deviation": "neutral", "voltage": "up"},
    "new_setting-long_episodes": {"steps": "neutral", "deviation": "neutral", "voltage": "up"},
    "new_setting-random_initial_pitch": {"steps": "neutral", "deviation": "neutral", "voltage": "neutral"},
    "new_setting+action_penalty": {"steps": "neutral", "deviation": "neutral", "voltage": "up"},
}
"""The paper's significance arrows of Table 2, typed in from its LaTeX (``\\improve`` -> ``"up"``,
``\\decline`` -> ``"down"``, ``\\neutral`` -> ``"neutral"``, the strings of
:func:`aero_jax.sweep.report.arrow`): per one-factor row, for steps to 4 deg, deviation and
voltage, the row against its reference (the ``baseline+...`` rows against Baseline, the
``new_setting...`` rows against New setting). The four Baseline rows' steps are "n/a" with an up
arrow in the paper: Baseline never reached 4 deg, they did. The paper's printed z values
follow from :data:`TABLE2`'s means and stds (e.g. New setting without normalization, steps:
(595000 - 40000) / sqrt(123119^2 + 11832^2) = 4.49); ``python -m aero_jax.analysis.agreement``
compares a study's pattern with this one."""
