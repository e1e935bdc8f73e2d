"""Tables and figures of a sweep: the paper's Table 2 (csv, md, tex) and Fig. 2 (Fig. 3 is
:func:`aero_jax.task.figures.plot_trace`).

The statistic is the paper's (Section V): z(X1, X2) = (mu1 - mu2) / sqrt(s1^2 + s2^2) of an
arm against its reference arm; ``up`` (significantly better, smaller) for z < -1, ``down`` for
z > 1, neutral otherwise. Means and standard deviations are over seeds (population std, as the
paper's "940000 +- 0" for a single successful run implies). Steps to 4 degrees are averaged
over the runs that reached 4 degrees; where the reference has none and the arm has some, the
paper writes "n/a" with an up arrow, and so do we.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass

import numpy as np

from aero_jax.config import count
from aero_jax.learner import ppo
from aero_jax.store.files import atomic_save_figure, pyplot
from aero_jax.task.evaluation import THRESHOLD_DEG

TABLE_COLUMNS = [
    "arm", "reference", "seeds", "steps_to_4_mean", "steps_to_4_std", "success_rate",
    "deviation_mean", "deviation_std", "voltage_mean", "voltage_std", "z_steps", "z_deviation",
    "z_voltage",
]
EXTRA_COLUMNS = ["generalization_mean", "generalization_std"]
"""After the paper's columns: mean deviation of the final policies on the seeded random profiles."""


def z_score(mu1, s1, mu2, s2) -> float:
    """The paper's z(X1, X2) = (mu1 - mu2) / sqrt(s1^2 + s2^2).

    NaN where it is undefined: a missing (None) or non-finite mean or spread, or both spreads
    zero (two constants, equal or not: with no spread there is no significance to measure, and
    the tables show "n/a"). The one definition of z (the sweep report and the SB3 cross-check).
    """
    if any(v is None or not np.isfinite(v) for v in (mu1, s1, mu2, s2)):
        return math.nan
    denom = math.sqrt(s1 ** 2 + s2 ** 2)
    return math.nan if denom == 0 else (mu1 - mu2) / denom


MIN_SUCCESSES_FOR_Z = 2
"""Successful runs each side needs for a z of the steps to 4 deg: the spread of one run's
steps is zero by construction, not a measured spread (the paper prints n/a there)."""


def steps_z(arm: "ArmStats", ref: "ArmStats") -> float:
    """z of the steps to 4 deg of ``arm`` against ``ref`` over their successful runs; NaN
    below :data:`MIN_SUCCESSES_FOR_Z` successes on either side."""
    if min(np.sum(arm.steps >= 0), np.sum(ref.steps >= 0)) < MIN_SUCCESSES_FOR_Z:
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
        out.append(ArmStats(a.name, a.label, a.reference, result.spec.seeds, steps[sl], dev_last[sl],
                            volt_last[sl], gen[sl]))
    return out


def table_rows(stats: list[ArmStats]) -> list[dict]:
    """The rows of ``table.csv`` (None where a value does not exist)."""
    by_name = {s.arm: s for s in stats}
    rows = []
    for s in stats:
        sm, ss = s.steps_stats()
        dm, ds = s.stats(s.deviation)
        vm, vs = s.stats(s.voltage)
        row = {"arm": s.arm, "reference": s.reference, "seeds": s.seeds, "steps_to_4_mean": sm,
               "steps_to_4_std": ss, "success_rate": s.success_rate, "deviation_mean": dm,
               "deviation_std": ds, "voltage_mean": vm, "voltage_std": vs,
               "z_steps": None, "z_deviation": None, "z_voltage": None}
        if s.generalization is not None:
            row["generalization_mean"], row["generalization_std"] = s.stats(s.generalization)
        ref = by_name.get(s.reference) if s.reference and s.reference != s.arm else None
        if ref is not None:
            for key, z in (
                ("z_steps", steps_z(s, ref)),
                ("z_deviation", z_score(dm, ds, *ref.stats(ref.deviation))),
                ("z_voltage", z_score(vm, vs, *ref.stats(ref.voltage))),
            ):
                row[key] = None if not np.isfinite(z) else z
            row["_steps_arrow"] = steps_arrow(row["z_steps"] if row["z_steps"] is not None else math.nan,
                                              s.success_rate, ref.success_rate)
        row["_label"] = s.label
        rows.append(row)
    return rows


def _cell(v) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def to_csv(rows: list[dict], extra_rows: list[dict] = ()) -> str:
    """``table.csv``: the paper's columns, then the generalization columns."""
    buf = io.StringIO()
    cols = TABLE_COLUMNS + EXTRA_COLUMNS
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in list(rows) + list(extra_rows):
        w.writerow([_cell(r.get(c)) for c in cols])
    return buf.getvalue()


_ARROWS_MD = {"up": "↑", "down": "↓", "neutral": "∼"}
_ARROWS_TEX = {"up": r"\improve", "down": r"\decline", "neutral": r"\neutral"}


def _steps_text(r) -> str:
    pct = f"{100 * r['success_rate']:.0f}%"
    if r["steps_to_4_mean"] is None:
        return f"n/a ± n/a ({pct})"
    return f"{r['steps_to_4_mean']:.0f} ± {r['steps_to_4_std']:.0f} ({pct})"


def _z_text(r, key, arrows) -> str:
    if r.get("reference") in (None, r["arm"]):
        return ""
    z = r.get(key)
    a = r.get("_steps_arrow", "neutral") if key == "z_steps" else arrow(z if z is not None else math.nan)
    return f"{'n/a' if z is None else f'{z:.2f}'} {arrows[a]}"


def _mean_std(m, s, digits=2) -> str:
    return "n/a" if m is None else f"{m:.{digits}f} ± {s:.{digits}f}"


def to_markdown(rows: list[dict], extra_rows: list[dict] = ()) -> str:
    """Table 2's layout in markdown (plus the generalization column)."""
    lines = ["| Method | steps to 4° | z | deviation (°) | z | voltage (V) | z | random profiles (°) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['_label']} | {_steps_text(r)} | {_z_text(r, 'z_steps', _ARROWS_MD)} | "
            f"{_mean_std(r['deviation_mean'], r['deviation_std'])} | {_z_text(r, 'z_deviation', _ARROWS_MD)} | "
            f"{_mean_std(r['voltage_mean'], r['voltage_std'])} | {_z_text(r, 'z_voltage', _ARROWS_MD)} | "
            f"{_mean_std(r.get('generalization_mean'), r.get('generalization_std'))} |")
    for r in extra_rows:
        steps = "" if r.get("steps_to_4_mean") is None else f"{r['steps_to_4_mean']:.0f}"
        lines.append(f"| {r['arm']} | {steps} |  | {_cell_2(r.get('deviation_mean'))} |  | "
                     f"{_cell_2(r.get('voltage_mean'))} |  | {_cell_2(r.get('generalization_mean'))} |")
    return "\n".join(lines) + "\n"


def _cell_2(v) -> str:
    return "" if v is None or not np.isfinite(v) else f"{v:.2f}"


def table_texts(stats: list[ArmStats], extra_rows: list[dict] = ()) -> dict[str, str]:
    """``{file name: text}`` of a sweep's tables: ``table.csv``, ``table.md``, ``table.tex``."""
    rows = table_rows(stats)
    return {"table.csv": to_csv(rows, extra_rows), "table.md": to_markdown(rows, extra_rows),
            "table.tex": to_latex(rows, extra_rows)}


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
"""The document around :func:`to_latex`'s tabular: the packages and the paper's macros it uses."""


_TEX_SPECIAL = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}",
                "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "\\": r"\textbackslash{}", "|": r"\textbar{}"}


def _tex_text(s: str) -> str:
    """A label as LaTeX text (an arm name's ``_`` or ``|`` would not compile or print as written)."""
    return "".join(_TEX_SPECIAL.get(c, c) for c in str(s))


def to_latex(rows: list[dict], extra_rows: list[dict] = ()) -> str:
    """Table 2's layout as a LaTeX document of its own (:data:`LATEX_PREAMBLE`: the packages and the
    paper's \\improve, \\decline, \\neutral macros declared)."""
    out = [LATEX_PREAMBLE, r"\begin{tabular}{@{}l|ll|ll|ll@{}}", r"\toprule",
           r"\textbf{Method} & \textbf{steps to \ang{4}} & $\boldsymbol{z}$ & \textbf{deviation (\unit{\degree})} "
           r"& $\boldsymbol{z}$ & \textbf{voltage (V)} & $\boldsymbol{z}$ \\ \midrule"]
    tex = lambda s: s.replace("±", r"$\pm$").replace("%", r"\%")
    for r in rows:
        out.append(f"{_tex_text(r['_label'])} & {tex(_steps_text(r))} & {_z_text(r, 'z_steps', _ARROWS_TEX)} & "
                   f"{tex(_mean_std(r['deviation_mean'], r['deviation_std']))} & "
                   f"{_z_text(r, 'z_deviation', _ARROWS_TEX)} & "
                   f"{tex(_mean_std(r['voltage_mean'], r['voltage_std']))} & "
                   f"{_z_text(r, 'z_voltage', _ARROWS_TEX)} \\\\")
    for r in extra_rows:
        steps = "" if r.get("steps_to_4_mean") is None else f"{r['steps_to_4_mean']:.0f}"
        out.append(f"{_tex_text(r['arm'])} & {steps} & & {_cell_2(r.get('deviation_mean'))} & & "
                   f"{_cell_2(r.get('voltage_mean'))} & \\\\")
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
    plot_deviation_curves(steps[has], result.per_arm(np.asarray(m.eval_deviation)[:, has]),
                          [a.name for a in result.spec.arms], [a.label for a in result.spec.arms],
                          result.spec.seeds, path)


def plot_deviation_curves(steps, dev, names: list[str], labels: list[str], seeds: int, path,
                          title_note: str = "") -> None:
    """Mean +- std over seeds of the evaluation deviation [deg] ``dev [arms, seeds, evaluations]``
    against the training steps ``[evaluations]``: the Baseline's arms and the New setting's side by
    side, a labelled log axis, the legends below the curves (they never cover one). The titles
    say what is drawn: the in-training evaluations (EvalCallback's, of the policy at each step;
    the final policy is ``eval_trace.png``'s), mean and std over ``seeds`` (NaN ignored)."""
    plt = pyplot()
    from matplotlib.ticker import FixedLocator, FormatStrFormatter, NullFormatter

    groups = [("baseline", [i for i, a in enumerate(names) if a.startswith("baseline")]),
              ("new_setting", [i for i, a in enumerate(names) if not a.startswith("baseline")])]
    groups = [g for g in groups if g[1]]
    rows = max(len(idx) for _, idx in groups)
    fig, axes = plt.subplots(1, len(groups), figsize=(7 * len(groups), 4.6 + 0.22 * rows), squeeze=False,
                             sharey=True)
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
        ax.set_title(f"{title} arms: in-training evaluations, mean ± std over {count(seeds, 'seed')}{title_note}",
                     fontsize=10)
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
