"""Tables and figures of a sweep: the paper's Table 2 (csv, md, tex), its uncertainty, Fig. 2
and the interval figure (Fig. 3 is :func:`aero_jax.task.figures.plot_trace`).

The paper's statistic (Section V): z(X1, X2) = (mu1 - mu2) / sqrt(s1^2 + s2^2) of an arm against
its reference arm; ``up`` (better, smaller) for z < -1, ``down`` for z > 1, neutral otherwise.
Means and standard deviations are over seeds (population std, as the paper's "940000 +- 0" for a
single successful run implies). z is an effect size, not a test: beside it each table carries
95 % intervals (a bootstrap over seeds for means, Wilson for success rates) and a test of each
arm against its reference with its p (:mod:`aero_jax.stats`). Steps to 4 degrees are averaged
over the runs that reached 4 degrees, and the paper's rule computes their z from a single
successful run too (:data:`MIN_SUCCESSES_FOR_Z`); where the reference has none and the arm has
some, the paper writes "n/a" with an up arrow, and so do we. Deviation and voltage are each
run's last in-graph evaluation on the paper's 80 s profile (the paper's evaluation after 1M
steps), not a re-evaluation of the final policy.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass

import numpy as np

from aero_jax import stats as st
from aero_jax.config import count
from aero_jax.learner import ppo
from aero_jax.store.files import atomic_save_figure, pyplot
from aero_jax.task.evaluation import THRESHOLD_DEG

ARM_COLUMNS = [
    "steps_to_4_mean",
    "steps_to_4_std",
    "success_rate",
    "deviation_mean",
    "deviation_std",
    "voltage_mean",
    "voltage_std",
]
"""One arm's Table 2 statistics over its seeds, as ``table.csv`` (and the cross-check) name them."""
TABLE_COLUMNS = [
    "arm",
    "reference",
    "seeds",
    *ARM_COLUMNS,
    "z_steps",
    "z_deviation",
    "z_voltage",
]
EXTRA_COLUMNS = ["generalization_mean", "generalization_std"]
"""After the paper's columns: mean deviation of the final policies on the seeded random profiles."""
STATS_COLUMNS = [
    "successes",
    "success_ci_low",
    "success_ci_high",
    "p_success",
    "steps_to_4_ci_low",
    "steps_to_4_ci_high",
    "p_steps",
    "p_steps_test",
    "deviation_ci_low",
    "deviation_ci_high",
    "deviation_iqm",
    "p_deviation",
    "p_deviation_test",
    "p_better_deviation",
    "voltage_ci_low",
    "voltage_ci_high",
    "p_voltage",
    "p_voltage_test",
]
"""Last: the uncertainty (95 % intervals: Wilson for the success rate, bootstrap over seeds for
the means), the IQM of the deviation, and per arm against its reference a two-sided test and its
p (Fisher's exact for the success rate; Welch's t, or a permutation test below
:data:`aero_jax.stats.FEW` runs a side, for the means) and P(a run of the arm has a smaller
deviation than a run of the reference)."""


def z_score(mu1, s1, mu2, s2) -> float:
    """The paper's z(X1, X2) = (mu1 - mu2) / sqrt(s1^2 + s2^2).

    NaN where it is undefined: a missing (None) or non-finite mean or spread, or both spreads
    zero (two constants, equal or not: with no spread there is no significance to measure, and
    the tables show "n/a"). The one definition of z (the sweep report and the SB3 cross-check).
    """
    if any(v is None or not np.isfinite(v) for v in (mu1, s1, mu2, s2)):
        return math.nan
    denom = math.sqrt(s1**2 + s2**2)
    return math.nan if denom == 0 else (mu1 - mu2) / denom


MIN_SUCCESSES_FOR_Z = 1
"""Successful runs each side needs for a z of the steps to 4 deg: the paper's rule. Its Table 2
prints a single success as "940000 +- 0" and computes z from it (the std of one run is 0, so z
is the difference over the other side's std; with one success on both sides z is undefined)."""
STRICT_MIN_SUCCESSES = 2
"""The stricter rule, an option (``agreement --rule strict``): a single run's std of 0 is not a
measured spread, so the steps' z needs two successes on each side."""


def steps_z(arm: "ArmStats", ref: "ArmStats", min_successes: int = MIN_SUCCESSES_FOR_Z) -> float:
    """z of the steps to 4 deg of ``arm`` against ``ref`` over their successful runs; NaN
    below ``min_successes`` successes on either side."""
    if min(np.sum(arm.steps >= 0), np.sum(ref.steps >= 0)) < min_successes:
        return math.nan
    return z_score(*arm.steps_stats(), *ref.steps_stats())


def arrow(z: float) -> str:
    """``up`` for z < -1 (better), ``down`` for z > 1 (worse), ``neutral`` otherwise."""
    if not np.isfinite(z):
        return "neutral"
    return "up" if z < -1 else ("down" if z > 1 else "neutral")


def steps_arrow(z: float, arm_success: float, ref_success: float) -> str:
    """Arrow of the steps column: z where both have successes; else who reached 4 degrees."""
    if np.isfinite(z):
        return arrow(z)
    if arm_success > 0 and ref_success == 0:
        return "up"
    if arm_success == 0 and ref_success > 0:
        return "down"
    return "neutral"


@dataclass
class ArmStats:
    arm: str
    label: str
    reference: str | None
    seeds: int
    steps: np.ndarray  # [S] env steps to 4 deg, -1 where never
    deviation: np.ndarray  # [S] deg at the last evaluation
    voltage: np.ndarray  # [S] V at the last evaluation
    generalization: np.ndarray | None = None  # [S] deg

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.steps >= 0))

    @property
    def successes(self) -> int:
        return int(np.sum(self.steps >= 0))

    @property
    def successful_steps(self) -> np.ndarray:
        """``[k]`` env steps to 4 deg of the runs that got there."""
        return np.asarray(self.steps)[np.asarray(self.steps) >= 0].astype(float)

    def steps_stats(self):
        ok = self.steps[self.steps >= 0]
        return (float(ok.mean()), float(ok.std())) if ok.size else (None, None)

    def stats(self, x):
        x = np.asarray(x, float)
        return (float(np.mean(x)), float(np.std(x))) if x.size else (None, None)


def arm_stats(result) -> list[ArmStats]:
    """Per-arm statistics of a :class:`aero_jax.sweep.runner.SweepResult`."""
    m = result.metrics
    steps = ppo.steps_to_threshold(np.asarray(m.eval_step), np.asarray(m.eval_deviation), THRESHOLD_DEG)
    eval_step = np.asarray(m.eval_step)
    last = np.argmax(np.where(eval_step >= 0, eval_step, -1), axis=1)  # iteration of the last eval
    rows = np.arange(eval_step.shape[0])
    dev_last = np.asarray(m.eval_deviation)[rows, last]
    volt_last = np.asarray(m.eval_voltage)[rows, last]
    gen = np.asarray(result.generalization).mean(axis=1)
    out = []
    for i, a in enumerate(result.spec.arms):
        sl = slice(i * result.spec.seeds, (i + 1) * result.spec.seeds)
        out.append(
            ArmStats(a.name, a.label, a.reference, result.spec.seeds, steps[sl], dev_last[sl], volt_last[sl], gen[sl])
        )
    return out


def table_rows(stats: list[ArmStats]) -> list[dict]:
    """The rows of ``table.csv`` (None where a value does not exist)."""
    by_name = {s.arm: s for s in stats}
    rows = []
    for s in stats:
        sm, ss = s.steps_stats()
        dm, ds = s.stats(s.deviation)
        vm, vs = s.stats(s.voltage)
        row = {
            "arm": s.arm,
            "reference": s.reference,
            "seeds": s.seeds,
            "steps_to_4_mean": sm,
            "steps_to_4_std": ss,
            "success_rate": s.success_rate,
            "deviation_mean": dm,
            "deviation_std": ds,
            "voltage_mean": vm,
            "voltage_std": vs,
            "z_steps": None,
            "z_deviation": None,
            "z_voltage": None,
        }
        if s.generalization is not None:
            row["generalization_mean"], row["generalization_std"] = s.stats(s.generalization)
        row.update(_uncertainty(s))
        ref = by_name.get(s.reference) if s.reference and s.reference != s.arm else None
        if ref is not None:
            for key, z in (
                ("z_steps", steps_z(s, ref)),
                ("z_deviation", z_score(dm, ds, *ref.stats(ref.deviation))),
                ("z_voltage", z_score(vm, vs, *ref.stats(ref.voltage))),
            ):
                row[key] = None if not np.isfinite(z) else z
            row["_steps_arrow"] = steps_arrow(
                row["z_steps"] if row["z_steps"] is not None else math.nan, s.success_rate, ref.success_rate
            )
            row.update(_tests(s, ref))
        row["_label"] = s.label
        rows.append(row)
    return rows


def _none(v):
    return None if v is None or not np.isfinite(v) else float(v)


def _uncertainty(s: ArmStats) -> dict:
    """One arm's 95 % intervals (Wilson for the success rate; a bootstrap over seeds for the
    means, the steps over the successful runs and only from two of them) and its IQM."""
    k, n = s.successes, len(s.steps)
    out = {"successes": k}
    out["success_ci_low"], out["success_ci_high"] = map(_none, st.wilson(k, n))
    ok = s.successful_steps
    lo, hi = st.bootstrap_ci(ok) if ok.size >= 2 else (math.nan, math.nan)
    out["steps_to_4_ci_low"], out["steps_to_4_ci_high"] = _none(lo), _none(hi)
    for name, x in (("deviation", s.deviation), ("voltage", s.voltage)):
        lo, hi = st.bootstrap_ci(x)
        out[f"{name}_ci_low"], out[f"{name}_ci_high"] = _none(lo), _none(hi)
    out["deviation_iqm"] = _none(float(st.iqm(s.deviation))) if len(s.deviation) else None
    return out


def _tests(s: ArmStats, ref: ArmStats) -> dict:
    """The arm against its reference: two-sided p of Fisher's exact test (success rate) and of
    :func:`aero_jax.stats.difference_p` (steps over the successful runs, deviation, voltage),
    the test's name beside each, and P(the arm's run has the smaller deviation)."""
    out = {"p_success": _none(st.fisher_p(s.successes, len(s.steps), ref.successes, len(ref.steps)))}
    for name, a, b in (
        ("steps", s.successful_steps, ref.successful_steps),
        ("deviation", s.deviation, ref.deviation),
        ("voltage", s.voltage, ref.voltage),
    ):
        p, test = st.difference_p(a, b)
        out[f"p_{name}"], out[f"p_{name}_test"] = _none(p), (test or None)
    out["p_better_deviation"] = _none(st.probability_of_improvement(s.deviation, ref.deviation))
    return out


def _cell(v) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def to_csv(rows: list[dict], extra_rows: list[dict] = ()) -> str:
    """``table.csv``: the paper's columns, the generalization columns, then the uncertainty
    (:data:`STATS_COLUMNS`)."""
    buf = io.StringIO()
    cols = TABLE_COLUMNS + EXTRA_COLUMNS + STATS_COLUMNS
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in list(rows) + list(extra_rows):
        w.writerow([_cell(r.get(c)) for c in cols])
    return buf.getvalue()


_ARROWS_MD = {"up": "↑", "down": "↓", "neutral": "∼"}
_ARROWS_TEX = {"up": r"\improve", "down": r"\decline", "neutral": r"\neutral"}


def _steps_text(r) -> str:
    reached = f"({r['successes']}/{r['seeds']})"
    if r["steps_to_4_mean"] is None:
        return f"never {reached}"
    return f"{r['steps_to_4_mean']:.0f} ± {r['steps_to_4_std']:.0f} {reached}"


def _z_text(r, key, arrows) -> str:
    if r.get("reference") in (None, r["arm"]):
        return ""
    z = r.get(key)
    a = r.get("_steps_arrow", "neutral") if key == "z_steps" else arrow(z if z is not None else math.nan)
    return f"{'n/a' if z is None else f'{z:.2f}'} {arrows[a]}"


def _mean_std(m, s, digits=2) -> str:
    return "n/a" if m is None else f"{m:.{digits}f} ± {s:.{digits}f}"


TABLE_LEGEND = (
    "Mean ± std (population) over the seeds; deviation and voltage: each run's last evaluation on the "
    '80 s profile; steps to 4°: over the runs that reached 4° (reached / seeds in brackets; "never": none did). '
    "z: the paper's effect size against the row's reference, ↑ better (z < −1), ↓ worse (z > 1), ∼ neither; "
    "it does not grow with the number of seeds and is not a test (the tests are in the next table). "
    "Random profiles: the final policies' mean deviation on the seeded random profiles."
)
UNCERTAINTY_LEGEND = (
    "95 % intervals: Wilson for reached 4°, a percentile bootstrap over the seeds (10^4 resamples) for the "
    "means; steps over the runs that reached 4°. p: two-sided, against the row's reference, not adjusted for "
    "the table's many comparisons (F Fisher's exact; W Welch's t; perm a permutation test, used when a side "
    "has fewer than 5 runs). IQM: interquartile mean of the deviation. P(better): the chance that a run of the "
    "arm ends with a smaller deviation than a run of the reference (0.5: no difference)."
)
_TESTS_SHORT = {"Welch": "W", "permutation": "perm", None: ""}


def _p_text(p, test=None) -> str:
    if p is None:
        return ""
    short = f" {_TESTS_SHORT.get(test, test)}" if test else ""
    return ("<0.001" if p < 0.001 else f"{p:.2g}" if p < 0.1 else f"{p:.2f}") + short


def _ci_text(m, lo, hi, digits=2) -> str:
    if m is None:
        return "n/a"
    if lo is None:
        return f"{m:.{digits}f}"
    return f"{m:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _reached_text(r) -> str:
    lo, hi = r.get("success_ci_low"), r.get("success_ci_high")
    ci = "" if lo is None else f" [{100 * lo:.0f}, {100 * hi:.0f} %]"
    return f"{r['successes']}/{r['seeds']}{ci}"


def _steps_ci_text(r) -> str:
    if r["steps_to_4_mean"] is None:
        return "never"
    if r.get("steps_to_4_ci_low") is None:
        return f"{r['steps_to_4_mean']:.0f} (one run)"
    return f"{r['steps_to_4_mean']:.0f} [{r['steps_to_4_ci_low']:.0f}, {r['steps_to_4_ci_high']:.0f}]"


def _uncertainty_cells(r) -> list[str]:
    has_ref = r.get("reference") not in (None, r["arm"])
    cell = (lambda key, test=None: _p_text(r.get(key), test)) if has_ref else (lambda key, test=None: "")
    better = r.get("p_better_deviation")
    return [
        _reached_text(r),
        cell("p_success", "F" if r.get("p_success") is not None else None),
        _steps_ci_text(r),
        cell("p_steps", r.get("p_steps_test")),
        _ci_text(r["deviation_mean"], r.get("deviation_ci_low"), r.get("deviation_ci_high")),
        "" if r.get("deviation_iqm") is None else f"{r['deviation_iqm']:.2f}",
        cell("p_deviation", r.get("p_deviation_test")),
        f"{better:.2f}" if has_ref and better is not None else "",
        _ci_text(r["voltage_mean"], r.get("voltage_ci_low"), r.get("voltage_ci_high")),
        cell("p_voltage", r.get("p_voltage_test")),
    ]


_UNCERTAINTY_HEADER = [
    "reached 4° [95 % CI]",
    "p",
    "steps to 4° [95 % CI]",
    "p",
    "deviation (°) [95 % CI]",
    "IQM",
    "p",
    "P(better)",
    "voltage (V) [95 % CI]",
    "p",
]


def to_markdown(rows: list[dict], extra_rows: list[dict] = ()) -> str:
    """Table 2's layout in markdown (plus the generalization column), its legend, then the
    uncertainty table (intervals, tests and p against each row's reference) and its legend."""
    lines = [
        "| Method | steps to 4° (reached) | z steps | deviation (°) | z deviation | voltage (V) | z voltage "
        "| random profiles (°) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['_label']} | {_steps_text(r)} | {_z_text(r, 'z_steps', _ARROWS_MD)} | "
            f"{_mean_std(r['deviation_mean'], r['deviation_std'])} | {_z_text(r, 'z_deviation', _ARROWS_MD)} | "
            f"{_mean_std(r['voltage_mean'], r['voltage_std'])} | {_z_text(r, 'z_voltage', _ARROWS_MD)} | "
            f"{_mean_std(r.get('generalization_mean'), r.get('generalization_std'))} |"
        )
    for r in extra_rows:
        steps = "" if r.get("steps_to_4_mean") is None else f"{r['steps_to_4_mean']:.0f}"
        lines.append(
            f"| {r['arm']} | {steps} |  | {_cell_2(r.get('deviation_mean'))} |  | "
            f"{_cell_2(r.get('voltage_mean'))} |  | {_cell_2(r.get('generalization_mean'))} |"
        )
    lines += [
        "",
        TABLE_LEGEND,
        "",
        "Uncertainty and tests:",
        "",
        "| Method | " + " | ".join(_UNCERTAINTY_HEADER) + " |",
        "|---" * (len(_UNCERTAINTY_HEADER) + 1) + "|",
    ]
    for r in rows:
        lines.append(f"| {r['_label']} | " + " | ".join(_uncertainty_cells(r)) + " |")
    lines += ["", UNCERTAINTY_LEGEND]
    return "\n".join(lines) + "\n"


def _cell_2(v) -> str:
    return "" if v is None or not np.isfinite(v) else f"{v:.2f}"


def table_texts(stats: list[ArmStats], extra_rows: list[dict] = ()) -> dict[str, str]:
    """``{file name: text}`` of a sweep's tables: ``table.csv``, ``table.md``, ``table.tex``."""
    rows = table_rows(stats)
    return {
        "table.csv": to_csv(rows, extra_rows),
        "table.md": to_markdown(rows, extra_rows),
        "table.tex": _to_latex(rows, extra_rows),
    }


LATEX_PREAMBLE = r"""% Table 2 of an aero_jax study. A document of its own: pdflatex table.tex. To use the table in a
% paper, copy what stands between the two "tabular" lines and put these packages and the paper's
% three macros (\providecommand: they stay yours if you have them) into your preamble.
\documentclass{article}
\usepackage[margin=1cm,landscape]{geometry}
\usepackage{amsmath,amssymb}
\usepackage{booktabs}
\usepackage[detect-all]{siunitx}
\usepackage{xcolor}
\definecolor{improvement}{RGB}{34,139,34}
\definecolor{decline}{RGB}{220,20,60}
\providecommand{\improve}{\textcolor{improvement}{\hfill $\uparrow$}}
\providecommand{\decline}{\textcolor{decline}{\hfill $\downarrow$}}
\providecommand{\neutral}{\hfill $\sim$}
\pagestyle{empty}
\begin{document}
% ---- tabular ----"""
LATEX_END = "% ---- end of tabular ----\n\\end{document}\n"
"""The document around :func:`_to_latex`'s tabular: the packages and the paper's macros it uses."""


_TEX_SPECIAL = {
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "\\": r"\textbackslash{}",
    "|": r"\textbar{}",
}


def _tex_text(s: str) -> str:
    """A label as LaTeX text (an arm name's ``_`` or ``|`` would not compile or print as written)."""
    return "".join(_TEX_SPECIAL.get(c, c) for c in str(s))


def _to_latex(rows: list[dict], extra_rows: list[dict] = ()) -> str:
    """Table 2's layout as a LaTeX document of its own (:data:`LATEX_PREAMBLE`: the packages and the
    paper's \\improve, \\decline, \\neutral macros declared), then the uncertainty table."""
    out = [
        LATEX_PREAMBLE,
        r"\begin{tabular}{@{}l|ll|ll|ll@{}}",
        r"\toprule",
        r"\textbf{Method} & \textbf{steps to \ang{4}} & $\boldsymbol{z}$ & \textbf{deviation (\unit{\degree})} "
        r"& $\boldsymbol{z}$ & \textbf{voltage (V)} & $\boldsymbol{z}$ \\ \midrule",
    ]
    tex = lambda s: s.replace("±", r"$\pm$").replace("%", r"\%").replace("°", r"\unit{\degree}")
    for r in rows:
        out.append(
            f"{_tex_text(r['_label'])} & {tex(_steps_text(r))} & {_z_text(r, 'z_steps', _ARROWS_TEX)} & "
            f"{tex(_mean_std(r['deviation_mean'], r['deviation_std']))} & "
            f"{_z_text(r, 'z_deviation', _ARROWS_TEX)} & "
            f"{tex(_mean_std(r['voltage_mean'], r['voltage_std']))} & "
            f"{_z_text(r, 'z_voltage', _ARROWS_TEX)} \\\\"
        )
    for r in extra_rows:
        steps = "" if r.get("steps_to_4_mean") is None else f"{r['steps_to_4_mean']:.0f}"
        out.append(
            f"{_tex_text(r['arm'])} & {steps} & & {_cell_2(r.get('deviation_mean'))} & & "
            f"{_cell_2(r.get('voltage_mean'))} & \\\\"
        )
    out += [
        r"\bottomrule",
        r"\end{tabular}",
        "",
        r"\bigskip",
        "",
        r"\begin{tabular}{@{}l|ll|ll|llll|ll@{}}",
        r"\toprule",
        r"\textbf{Method} & "
        + " & ".join(tex(h).replace("[95 \\% CI]", r"[95\,\% CI]") for h in _UNCERTAINTY_HEADER)
        + r" \\ \midrule",
    ]
    for r in rows:
        out.append(
            f"{_tex_text(r['_label'])} & "
            + " & ".join(tex(c).replace("<", r"$<$") for c in _uncertainty_cells(r))
            + r" \\"
        )
    out += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(out) + "\n" + LATEX_END


# --------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------


LOG_TICKS_DEG = (0.5, 1, 2, 3, 4, 5, 7, 10, 15, 20, 30, 50, 100)
"""Labelled ticks of the deviation's log axis: readable from the threshold to a Baseline's ~16 deg."""


def plot_curves(result, path) -> None:
    """Fig. 2 of a finished sweep: :func:`plot_deviation_curves` of its evaluations."""
    m = result.metrics
    steps = np.asarray(m.eval_step)[0]
    has = steps >= 0
    plot_deviation_curves(
        steps[has],
        result.per_arm(np.asarray(m.eval_deviation)[:, has]),
        [a.name for a in result.spec.arms],
        [a.label for a in result.spec.arms],
        result.spec.seeds,
        path,
    )


def plot_deviation_curves(
    steps, dev, names: list[str], labels: list[str], seeds: int, path, title_note: str = ""
) -> None:
    """Mean +- std over seeds of the evaluation deviation [deg] ``dev [arms, seeds, evaluations]``
    against the training steps ``[evaluations]``: the Baseline's arms and the New setting's side by
    side, a labelled log axis, the legends below the curves (they never cover one). The titles
    say what is drawn: the in-training evaluations (EvalCallback's, of the policy at each step;
    the final policy is ``eval_trace.png``'s), mean and std over ``seeds`` (NaN ignored)."""
    plt = pyplot()
    from matplotlib.ticker import FixedLocator, FormatStrFormatter, NullFormatter

    groups = [
        ("baseline", [i for i, a in enumerate(names) if a.startswith("baseline")]),
        ("new_setting", [i for i, a in enumerate(names) if not a.startswith("baseline")]),
    ]
    groups = [g for g in groups if g[1]]
    rows = max(len(idx) for _, idx in groups)
    fig, axes = plt.subplots(1, len(groups), figsize=(7 * len(groups), 4.6 + 0.22 * rows), squeeze=False, sharey=True)
    cmap = plt.get_cmap("tab20")
    finite = np.asarray(dev)[np.isfinite(dev)]
    hi = max(float(finite.max()) * 1.3 if finite.size else 20.0, 2 * THRESHOLD_DEG)
    lo = min(float(finite.min()) / 1.3 if finite.size else 1.0, THRESHOLD_DEG / 2)
    for ax, (title, idx) in zip(axes[0], groups):
        for j, i in enumerate(idx):
            with np.errstate(invalid="ignore"):
                mu, sd = np.nanmean(dev[i], axis=0), np.nanstd(dev[i], axis=0)
            c = cmap(j % 20)
            ax.plot(steps, mu, color=c, label=labels[i], lw=1.5)
            ax.fill_between(steps, np.maximum(mu - sd, lo), mu + sd, color=c, alpha=0.15)
        ax.axhline(THRESHOLD_DEG, color="k", ls="--", lw=1, label="4° threshold")
        ax.set_xlabel("training steps")
        ax.set_title(
            f"{title} arms: in-training evaluations, mean ± std over {count(seeds, 'seed')}{title_note}", fontsize=10
        )
        ax.set_yscale("log")
        ax.set_ylim(lo, hi)
        ax.yaxis.set_major_locator(FixedLocator([t for t in LOG_TICKS_DEG if lo <= t <= hi]))
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, frameon=False)
    axes[0][0].set_ylabel("mean |θ − r| on the 80 s evaluation profile [°]")
    fig.tight_layout()
    atomic_save_figure(fig, path)


def plot_intervals(rows: list[dict], path, title: str = "") -> None:
    """The field's interval figure (rliable's ``plot_interval_estimates`` style) of a table's rows:
    per arm, the point estimate and its 95 % interval of the success rate (Wilson), the steps to
    4 deg over the successful runs, the deviation (mean, and the IQM as a hollow mark) and the
    voltage (bootstrap over seeds), each run's last evaluation; the references' rows in black."""
    plt = pyplot()
    panels = [
        ("reached 4° [%]", "success_rate", "success_ci_low", "success_ci_high", 100.0),
        (
            "steps to 4° (runs that reached it) [thousands]",
            "steps_to_4_mean",
            "steps_to_4_ci_low",
            "steps_to_4_ci_high",
            1e-3,
        ),
        ("deviation [°]", "deviation_mean", "deviation_ci_low", "deviation_ci_high", 1.0),
        ("voltage [V]", "voltage_mean", "voltage_ci_low", "voltage_ci_high", 1.0),
    ]
    n = len(rows)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels) + 2.5, 0.42 * n + 1.6), sharey=True)
    palette = [c for i, c in enumerate(plt.get_cmap("tab10").colors) if i != 7]  # no grey: grey reads as a reference
    y = np.arange(n)[::-1]
    for ax, (name, key, lo_key, hi_key, scale) in zip(axes, panels):
        for i, r in enumerate(rows):
            is_ref = r.get("reference") in (None, r["arm"])
            color = "black" if is_ref else palette[i % len(palette)]
            m, lo, hi = r.get(key), r.get(lo_key), r.get(hi_key)
            if m is None:
                ax.text(
                    0.02,
                    y[i],
                    "never" if key == "steps_to_4_mean" else "n/a",
                    va="center",
                    fontsize=8,
                    color="0.4",
                    transform=ax.get_yaxis_transform(),
                )
                continue
            if lo is not None:
                ax.barh(y[i], (hi - lo) * scale, left=lo * scale, height=0.6, color=color, alpha=0.45)
            ax.plot([m * scale], [y[i]], "|", color=color, ms=14, mew=2.5)
            if key == "deviation_mean" and r.get("deviation_iqm") is not None:
                ax.plot([r["deviation_iqm"]], [y[i]], "o", mfc="none", color=color, ms=5)
        if key == "deviation_mean":
            ax.axvline(THRESHOLD_DEG, color="k", ls="--", lw=0.8)
        ax.set_title(name, fontsize=10)
        ax.grid(True, axis="x", alpha=0.3)
    axes[0].set_yticks(y)
    axes[0].set_yticklabels([f"{r['_label']} (n = {r['seeds']})" for r in rows], fontsize=8)
    axes[0].set_xlim(-3, 103)
    fig.suptitle(
        title
        or "95 % intervals over the seeds: Wilson for the success rate, a bootstrap over seeds for "
        "the means (bar: interval, tick: mean, ring: IQM); each run's last evaluation",
        fontsize=10,
    )
    fig.tight_layout()
    atomic_save_figure(fig, path)
