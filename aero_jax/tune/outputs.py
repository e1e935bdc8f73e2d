"""A search's files, each written atomically: ``trials.csv`` (every trial), ``best.toml`` (the
best configurations, or a Pareto front's members, as a sweep to rerun at more seeds), with
several objectives ``pareto.csv`` and ``pareto.png`` (the front: deviation against voltage,
coloured by steps to 4 deg, beside a committed study's formulations), ``pareto_reference.csv``
(which trials dominate each of those formulations), ``importances.json`` (Optuna's parameter
importances per objective) and Optuna's own matplotlib plots.

``trials.csv`` writes ``never`` where a run (a seed's column) or every run of a trial (the mean
column) never reached 4 deg: the objective Optuna was told (``objective`` / ``objective_NAME``)
counts such a run as the steps per run + 1, so that it ranks behind every run that got there.
"""

from __future__ import annotations

import csv
import io
import json
import math
import warnings
from pathlib import Path

import numpy as np

from aero_jax.config import ConfigError
from aero_jax.learner.ppo import PPOConfig
from aero_jax.store import files
from aero_jax.sweep import spec as sweep_spec
from aero_jax.tune import batches
from aero_jax.tune.spec import OBJECTIVES, TuneSpec, arm_name

TRIALS_CSV = "trials.csv"
BEST_TOML = "best.toml"
PARETO_CSV = "pareto.csv"
PARETO_PNG = "pareto.png"
PARETO_REFERENCE_CSV = "pareto_reference.csv"
IMPORTANCES = "importances.json"
PLOTS = ("optimization_history.png", "param_importances.png", "parallel_coordinate.png")
METRICS = ("final_deviation", "voltage", "steps_to_4", "auc")
NEVER = "never"
"""trials.csv's cell for steps to 4 deg that were never reached."""


def fmt(v) -> str:
    return "failed" if v is None or not np.isfinite(v) else f"{v:.4g}"


def fmt_values(spec: TuneSpec, row: dict) -> str:
    """A trial's told objectives, in words."""
    if not spec.multi:
        return fmt(row["objective"])
    return "(" + ", ".join(f"{k} {fmt(row[f'objective_{k}'])}" for k in spec.objectives) + ")"


def _told(spec: TuneSpec, t) -> list | None:
    if t is None or t.state.name != "COMPLETE":
        return None
    return list(t.values) if t.values is not None else None


def rows(spec: TuneSpec, out: Path, study) -> list[dict]:
    """One row per recorded trial: number, batch, program, state, the objectives (what Optuna
    was told), each objective per seed, the mean of every metric (steps to 4 deg: over the seeds
    that reached it, :data:`NEVER` when none did) and the success rate, the params; with several
    objectives whether the trial is on the Pareto front."""
    trials = {t.number: t for t in study.get_trials(deepcopy=False)}
    front = {t.number for t in study.best_trials} if spec.multi else set()
    metrics = METRICS + tuple(k for k in ("robust_deviation", "generalization") if k in spec.objectives)
    table = []
    for record in batches.batch_records(out):
        bdir = batches.batch_dir(out, record["batch"])
        values = batches.batch_values(spec, bdir, record)
        for e in record["trials"]:
            t, v = trials.get(e["number"]), values.get(e["number"])
            told = _told(spec, t)
            row = {
                "number": e["number"],
                "batch": record["batch"],
                "program": e["program"],
                "state": t.state.name if t is not None else "MISSING",
            }
            if spec.multi:
                row.update({f"objective_{k}": None if told is None else told[i] for i, k in enumerate(spec.objectives)})
                row["pareto"] = int(e["number"] in front)
            else:
                row["objective"] = None if told is None else told[0]
            for k in spec.objectives:
                for s in range(spec.seeds):
                    x = None if v is None else float(v[k][s])
                    row[f"{k}_seed_{s}"] = NEVER if k == "steps_to_4" and v is not None and not v["success"][s] else x
            for k in metrics:
                if v is None:
                    row[k] = None
                elif k == "steps_to_4":
                    reached = v["steps_to_4"][v["success"] > 0]
                    row[k] = float(np.mean(reached)) if reached.size else NEVER
                else:
                    row[k] = float(np.mean(v[k]))
            row["success_rate"] = None if v is None else float(np.mean(v["success"]))
            row.update({f"param_{k}": val for k, val in e["params"].items()})
            row["_params"] = e["params"]
            table.append(row)
    return table


def _cell(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list):
        return "x".join(str(x) for x in v)
    return str(v)


def trials_csv(table: list[dict]) -> str:
    buf = io.StringIO()
    cols = [c for c in (table[0] if table else {}) if not c.startswith("_")]
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in table:
        w.writerow([_cell(r.get(c)) for c in cols])
    return buf.getvalue()


def _key(spec: TuneSpec, r: dict):
    return r["objective"] if not spec.multi else r[f"objective_{spec.objectives[0]}"]


def ranked(table: list[dict], spec: TuneSpec | None = None) -> list[dict]:
    """The completed trials, best first (ties by trial number); with several objectives, the
    Pareto front by its first objective."""
    if spec is not None and spec.multi:
        done = [r for r in table if r["state"] == "COMPLETE" and r.get("pareto")]
        return sorted(done, key=lambda r: (_key(spec, r), r["number"]))
    done = [r for r in table if r["state"] == "COMPLETE" and r["objective"] is not None]
    return sorted(done, key=lambda r: (r["objective"], r["number"]))


def best_line(spec: TuneSpec, table: list[dict]) -> str:
    top = ranked(table, spec)
    if not top:
        return "none yet (no trial completed)"
    if spec.multi:
        return f"Pareto front so far: trials {', '.join(str(r['number']) for r in top[:12])}"
    r = top[0]
    return (
        f"best so far trial {r['number']} {fmt(r['objective'])} "
        f"({', '.join(f'{k} {_cell(v)}' for k, v in r['_params'].items())})"
    )


def _front_members(spec: TuneSpec, table: list[dict]) -> list[dict]:
    """What ``best.toml`` reruns: the :attr:`TuneSpec.best` best trials; with several
    objectives the front's members, at most ``best`` of them spread evenly along the front
    (by its first objective, both ends kept) with its knee (:func:`knee`) among them."""
    top = ranked(table, spec)
    if not spec.multi or len(top) <= spec.best:
        return top[: spec.best]
    idx = list(np.unique(np.round(np.linspace(0, len(top) - 1, spec.best)).astype(int)))
    k = knee(spec, top)
    if k not in idx and len(idx) > 2:  # the inner member nearest the knee gives way to it
        inner = min(range(1, len(idx) - 1), key=lambda j: (abs(idx[j] - k), j))
        idx[inner] = k
    return [top[i] for i in sorted(idx)]


def knee(spec: TuneSpec, front: list[dict]) -> int:
    """The index in ``front`` of its knee: the member nearest the ideal point (each objective's
    best over the front) once every told objective is scaled to [0, 1] over the front, so that
    degrees, volts and steps weigh alike; ties to the first. An objective equal on the whole front
    counts for nothing."""
    v = np.asarray([[r[f"objective_{k}"] for k in spec.objectives] for r in front], dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    scaled = (v - lo) / np.where(hi > lo, hi - lo, 1.0)
    return int(np.argmin(np.linalg.norm(scaled, axis=1)))


def _default_static(spec: TuneSpec, name: str):
    value = spec.ppo.get(name, getattr(PPOConfig(), name))
    return list(value) if isinstance(value, tuple) else value


def _best_sweeps(
    spec: TuneSpec, out: Path, table: list[dict], chosen: list[dict] | None = None, stem: str = "best"
) -> dict[str, tuple[sweep_spec.SweepSpec, str]]:
    """``{file name: (sweep, comment)}``: :func:`_front_members` as sweeps at ``best_seeds`` seeds
    from ``best_seed_offset`` (seeds the search did not train), each trial an arm against the
    formulation at the search's fixed PPO settings (untuned). Trials that differ in a static
    field cannot share a program: ``best.toml`` holds those of the best trial's static values,
    ``best_2.toml``... the others. With ``compare_with``, that preset untuned is the reference
    of every other arm (the searched preset untuned among them). ``chosen`` (with ``stem``
    ``"rerun"``: ``rerun.toml``...) replaces the front's members by trials a user picked."""
    top = _front_members(spec, table) if chosen is None else chosen
    front = ranked(table, spec) if spec.multi else []
    knee_number = front[knee(spec, front)]["number"] if front else None
    static = [p.name for p in spec.static_params]
    groups: dict[str, list[dict]] = {}
    for r in top:
        groups.setdefault(repr([r["_params"][k] for k in static]), []).append(r)
    what = "chosen trials" if chosen is not None else "Pareto front's members" if spec.multi else "best"
    objectives = "; ".join(f"{k}: {OBJECTIVES[k]}" for k in spec.objectives)
    sweeps = {}
    for i, members in enumerate(groups.values()):
        name = f"{stem}.toml" if i == 0 else f"{stem}_{i + 1}.toml"
        values = {k: members[0]["_params"][k] for k in static}
        untuned = all(values[k] == _default_static(spec, k) for k in static)
        trained = (
            f"seed {spec.seed_offset}"
            if spec.seeds == 1
            else f"seeds {spec.seed_offset}-{spec.seed_offset + spec.seeds - 1}"
        )
        comment = [
            f"The {what} ({len(members)}) of {len(table)} trials of the search {spec.name} ({spec.path}),",
            f"written by python -m aero_jax.tune. Objective{'s' if spec.multi else ''} {objectives}.",
            f"Each trial reruns at {spec.best_seeds} seeds from seed {spec.best_seed_offset} (the search "
            f"trained {trained}):",
            f"  python -m aero_jax.sweep {Path(out) / name} --out {Path(out) / name[:-5]}",
        ]
        if not untuned:
            comment += [
                "Its static PPO values differ from the search's fixed ones, so the untuned arm",
                "cannot train in this program: compare against a sweep of its own.",
            ]
        arms, reference = {}, None
        overrides = {"overrides": dict(spec.overrides)} if spec.overrides else {}
        if untuned:  # the reference arms: compare_with's preset, the searched one, untuned
            for preset in ([spec.compare_with] if spec.compare_with else []) + [spec.preset]:
                arms[preset] = {
                    "preset": preset,
                    "label": preset + " untuned",
                    **({"reference": reference} if reference else {}),
                    **overrides,
                }
                reference = reference or preset
            reference = spec.compare_with or spec.preset
        for r in members:
            shown = fmt_values(spec, r)
            mark = ", the front's knee" if r["number"] == knee_number else ""
            label = (
                f"trial {r['number']}{mark} ({', '.join(spec.objectives)} {shown} at {spec.seeds} "
                f"seed{'s' if spec.seeds > 1 else ''})"
            )
            arms[arm_name(spec, r["number"])] = batches.trial_arm(spec, r["_params"], label, reference)
        raw = {
            "sweep": {
                "description": f"the {what} of the search {spec.name}",
                "seeds": spec.best_seeds,
                "total_timesteps": spec.total_timesteps,
                "eval_freq": spec.eval_freq,
                "chunk_iterations": spec.chunk_iterations,
                "seed_offset": spec.best_seed_offset,
            },
            "ppo": {**spec.ppo, **values},
            "arms": arms,
        }
        sweeps[name] = (sweep_spec.from_table(raw, str(Path(out) / name), name[:-5]), "\n".join(comment))
    return sweeps


def best_tomls(spec: TuneSpec, out: Path, table: list[dict]) -> dict[str, str]:
    """``{file name: text}`` of :func:`_best_sweeps` (``SweepSpec.to_toml``)."""
    return {name: sweep.to_toml(comment) for name, (sweep, comment) in _best_sweeps(spec, out, table).items()}


def rerun_tomls(spec: TuneSpec, out: Path, table: list[dict], numbers: list[int]) -> dict[str, str]:
    """``{file name: text}``: ``rerun.toml`` (``rerun_2.toml``... for other static PPO values),
    the trials ``numbers`` (completed ones, in the order given) as ``best.toml`` reruns the
    front: at ``best_seeds`` fresh seeds beside ``compare_with`` and the searched preset
    untuned. A ConfigError names a trial that is not a completed one of the search."""
    by_number = {r["number"]: r for r in table}
    for n in numbers:
        r = by_number.get(n)
        if r is None or r["state"] != "COMPLETE":
            state = "not a trial of the search" if r is None else f"{r['state'].lower()}, not complete"
            done = sum(1 for r in table if r["state"] == "COMPLETE")
            raise ConfigError(f"--rerun {n}: {state} (the search in {out} has {done} completed trials)")
    chosen = [by_number[n] for n in dict.fromkeys(numbers)]
    sweeps = _best_sweeps(spec, out, table, chosen=chosen, stem="rerun")
    return {name: sweep.to_toml(comment) for name, (sweep, comment) in sweeps.items()}


def _pareto_csv(spec: TuneSpec, table: list[dict]) -> str:
    """The front's members, by the first objective: number, the told objectives, the metrics,
    the params."""
    return trials_csv([{k: v for k, v in r.items() if "_seed_" not in k} for r in ranked(table, spec)])


def write_tables(spec: TuneSpec, out: Path, study) -> list[dict]:
    """``trials.csv``, ``pareto.csv`` (several objectives) and the ``best*.toml`` files; the rows."""
    out = Path(out)
    table = rows(spec, out, study)
    files.atomic_write_text(out / TRIALS_CSV, trials_csv(table))
    if spec.multi:
        files.atomic_write_text(out / PARETO_CSV, _pareto_csv(spec, table))
    texts = best_tomls(spec, out, table)
    for old in out.glob("best*.toml"):
        if old.name not in texts:
            old.unlink()
    for name, text in texts.items():
        files.atomic_write_text(out / name, text)
    return table


def _num(v) -> float:
    return float(v) if isinstance(v, (int, float)) and v is not None else math.nan


def _reference_points(spec: TuneSpec) -> list[dict]:
    """The arms of ``pareto_reference`` (a finished study's ``table.csv``): name, deviation,
    voltage and steps to 4 deg (their means over seeds)."""
    if not spec.pareto_reference:
        return []
    steps_per_run = _steps_per_run(Path(spec.pareto_reference))
    with open(Path(spec.pareto_reference) / "table.csv", newline="") as fh:
        out = []
        for r in csv.DictReader(fh):
            if spec.pareto_reference_arms and r.get("arm") not in spec.pareto_reference_arms:
                continue
            try:
                out.append(
                    {
                        "arm": r["arm"],
                        "deviation": float(r["deviation_mean"]),
                        "voltage": float(r["voltage_mean"]),
                        "steps": float(r["steps_to_4_mean"]) if r.get("steps_to_4_mean") else math.nan,
                        "steps_told": _reference_told_steps(r, steps_per_run),
                        "seeds": int(float(r["seeds"])) if r.get("seeds") else None,
                        "generalization": float(r["generalization_mean"]) if r.get("generalization_mean") else math.nan,
                    }
                )
            except (KeyError, ValueError):
                continue
        return out


REFERENCE_OBJECTIVES = {
    "final_deviation": "deviation",
    "voltage": "voltage",
    "steps_to_4": "steps_told",
    "generalization": "generalization",
}
"""The objectives a reference study's ``table.csv`` gives for its arms (robust_deviation it does not)."""


def _seeds_text(refs: list[dict]) -> str:
    seeds = sorted({p["seeds"] for p in refs if p.get("seeds")})
    return "n = " + " or ".join(str(n) for n in seeds) + " seeds each" if seeds else "seeds unknown"


def _reference_told_steps(row: dict, steps_per_run: float) -> float:
    """A reference arm's steps to 4 deg as a trial's objective counts them: the mean over its
    seeds with a run that never got there at the study's steps per run + 1 (from ``table.csv``'s
    mean over the runs that did, its success count and seeds); NaN where a column is missing."""
    try:
        seeds, k = int(row["seeds"]), int(float(row["successes"]))
        reached = float(row["steps_to_4_mean"]) if k else 0.0
    except (KeyError, ValueError, TypeError):
        return math.nan
    return (k * reached + (seeds - k) * (steps_per_run + 1)) / seeds


def _steps_per_run(study: Path) -> float:
    try:
        return float(json.loads((study / "manifest.json").read_text())["steps_per_run"])
    except (OSError, ValueError, KeyError):
        return math.nan


def reference_dominance(spec: TuneSpec, table: list[dict]) -> list[dict]:
    """Whether each ``pareto_reference`` arm lies on the search's front: one row per arm with its
    objectives (the reference study's means over its own seeds, steps counted as
    :func:`_reference_told_steps`) and the completed trials that dominate it (no worse in every
    objective the reference gives, better in one; told values, means over the search's seeds).
    A screening, not a test: the two sides are means over different seeds (3 against 10 in the
    formulation searches); ``best.toml``'s rerun at fresh seeds tests the front's members."""
    refs = _reference_points(spec)
    keys = [k for k in spec.objectives if k in REFERENCE_OBJECTIVES]
    if not refs or not keys:
        return []
    trials = []
    for r in table:
        if r["state"] != "COMPLETE":
            continue
        told = [r.get(f"objective_{k}") for k in keys]  # a search of several objectives (write_figures)
        if all(isinstance(v, (int, float)) and math.isfinite(v) for v in told):
            trials.append((r["number"], np.asarray(told, dtype=np.float64)))
    out = []
    for p in refs:
        ref = np.asarray([p[REFERENCE_OBJECTIVES[k]] for k in keys], dtype=np.float64)
        dominating = [n for n, v in trials if bool(np.all(v <= ref) and np.any(v < ref))]
        row = {"arm": p["arm"], "seeds": p["seeds"], **{k: float(x) for k, x in zip(keys, ref)}}
        known = bool(np.isfinite(ref).all())  # a reference column missing: no verdict
        row["on_front"] = int(not dominating) if known else None
        row["dominated_by"] = " ".join(str(n) for n in sorted(dominating)) if known else None
        out.append(row)
    return out


def _write_pareto_figure(spec: TuneSpec, out: Path, table: list[dict]) -> None:
    """``pareto.png``: each completed trial's mean final deviation against its mean voltage
    (grey), the front's members coloured by steps to 4 deg (the told value), its knee ringed, and the
    ``pareto_reference`` study's arms (stars, labelled) on the same axes and colours."""
    plt = files.pyplot()
    done = [r for r in table if r["state"] == "COMPLETE"]
    front = ranked(table, spec)
    refs = _reference_points(spec)
    steps = [r["steps_to_4"] if isinstance(r["steps_to_4"], float) else spec.total_timesteps + 1 for r in front]
    steps += [p["steps"] for p in refs if math.isfinite(p["steps"])]
    vmin, vmax = (max(min(steps), 1.0), max(max(steps), 2.0)) if steps else (1.0, 2.0)
    # Log colours: steps run 10^4 to 10^6, and the fast trials (2-10 x 10^4) are those to tell apart.
    norm = plt.matplotlib.colors.LogNorm(vmin=vmin, vmax=max(vmax, vmin * 1.01))
    fig, ax = plt.subplots(figsize=(8, 5.5))
    ax.scatter(
        [_num(r["final_deviation"]) for r in done],
        [_num(r["voltage"]) for r in done],
        s=14,
        color="0.75",
        label=f"trials ({len(done)})",
    )
    if front:
        sc = ax.scatter(
            [_num(r["final_deviation"]) for r in front],
            [_num(r["voltage"]) for r in front],
            c=steps[: len(front)],
            cmap="viridis",
            norm=norm,
            s=46,
            edgecolor="k",
            label=f"Pareto front ({len(front)})",
            zorder=3,
        )
        for r in front:
            ax.annotate(
                str(r["number"]),
                (_num(r["final_deviation"]), _num(r["voltage"])),
                fontsize=7,
                xytext=(3, 3),
                textcoords="offset points",
            )
        k = front[knee(spec, front)]
        ax.scatter(
            [_num(k["final_deviation"])],
            [_num(k["voltage"])],
            s=220,
            facecolors="none",
            edgecolors="C1",
            linewidths=2,
            label=f"the front's knee (trial {k['number']})",
            zorder=5,
        )
        label = "steps to 4 deg\n(mean over the seeds that got there; none did: steps per run + 1)"
        fig.colorbar(sc, ax=ax, label=label)
    if refs:
        ax.scatter(
            [p["deviation"] for p in refs],
            [p["voltage"] for p in refs],
            marker="*",
            s=160,
            c=[p["steps"] for p in refs],
            cmap="viridis",
            norm=norm,
            edgecolor="C3",
            label=f"{Path(spec.pareto_reference).name} at SB3 defaults ({_seeds_text(refs)})",
            zorder=4,
        )
        for p in refs:
            ax.annotate(
                p["arm"],
                (p["deviation"], p["voltage"]),
                fontsize=7,
                color="C3",
                xytext=(4, -8),
                textcoords="offset points",
            )
    ax.set_xlabel("final deviation [deg] (last evaluation, mean over seeds)")
    ax.set_ylabel("mean |voltage| [V] (last evaluation, mean over seeds)")
    ax.set_title(
        f"search {spec.name}: {len(done)} trials x {spec.seeds} seed{'s' if spec.seeds > 1 else ''} "
        f"(n = {spec.seeds} per point)\nobjectives {', '.join(spec.objectives)}",
        fontsize=10,
    )
    # Log axes: a front spans 1-16 V and 2-10 deg, its knee sits in the corner a linear axis crowds.
    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_formatter(plt.matplotlib.ticker.ScalarFormatter())
        axis.set_minor_formatter(plt.matplotlib.ticker.FuncFormatter(_minor_tick))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    files.atomic_save_figure(fig, Path(out) / PARETO_PNG)


def _importance_evaluator():
    """PED-ANOVA where Optuna has it (deterministic: the same trials give the same importances),
    for ``importances.json`` and the plot alike; else Optuna's default."""
    evaluator = getattr(batches._optuna().importance, "PedAnovaImportanceEvaluator", None)
    return evaluator() if evaluator else None


def _minor_tick(x: float, _pos) -> str:
    """Minor ticks of a log axis labelled at 2, 3, 5 (and their decades), the rest blank."""
    mantissa = x / 10 ** math.floor(math.log10(x)) if x > 0 else 0
    return f"{x:g}" if round(mantissa, 6) in (2.0, 3.0, 5.0) else ""


def importances(spec: TuneSpec, study) -> dict:
    """Optuna's parameter importances for each objective (``{objective: {param: importance}}``),
    with several objectives also ``"pareto_front"``: the importance for getting near the front
    without preferring an objective (PED-ANOVA's top trials by non-domination rank). An entry
    Optuna cannot rank (too few trials, one distinct value) is left out."""
    optuna = batches._optuna()
    found, evaluator = {}, _importance_evaluator()
    targets = {name: (lambda t, i=i: t.values[i]) if spec.multi else None for i, name in enumerate(spec.objectives)}
    if spec.multi and evaluator is not None:
        targets["pareto_front"] = None
    for name, target in targets.items():
        try:
            with warnings.catch_warnings():  # "computes the importances ... to achieve low target values": minimised
                warnings.filterwarnings("ignore", message=".*achieve low `target` values", category=UserWarning)
                ranked = optuna.importance.get_param_importances(study, evaluator=evaluator, target=target)
            found[name] = {k: float(v) for k, v in ranked.items()}
        except Exception:  # too few completed trials, one distinct value...
            continue
    return found


def write_figures(spec: TuneSpec, study, out: Path, table: list[dict], plots: bool = True) -> list[str]:
    """The Pareto figure, ``pareto_reference.csv`` and ``importances.json`` (several objectives), Optuna's plots
    (``plots``); a note for each that could not be drawn."""
    notes = []
    if spec.multi:
        _write_pareto_figure(spec, out, table)
        dominance = reference_dominance(spec, table)
        if dominance:
            files.atomic_write_text(Path(out) / PARETO_REFERENCE_CSV, trials_csv(dominance))
    found = importances(spec, study)
    files.atomic_write_text(Path(out) / IMPORTANCES, json.dumps(found, indent=1, sort_keys=True) + "\n")
    if plots:
        notes += _write_plots(study, out, spec)
    return notes


def _write_plots(study, out: Path, spec: TuneSpec) -> list[str]:
    """Optuna's optimization history, parameter importances and parallel coordinates (its
    matplotlib versions), per objective when there are several (``NAME_OBJECTIVE.png``); a note
    for each that Optuna could not draw (too few trials)."""
    batches._optuna()  # a clear error where Optuna is not installed
    plt = files.pyplot()  # the Agg backend, before Optuna imports pyplot
    from optuna.visualization import matplotlib as vis

    notes = []
    for i, objective in enumerate(spec.objectives):
        target = (lambda t, i=i: t.values[i]) if spec.multi else None
        suffix = f"_{objective}" if spec.multi else ""
        makers = {
            f"optimization_history{suffix}.png": lambda s, target=target, objective=objective: (
                vis.plot_optimization_history(s, target=target, target_name=objective)
            ),
            f"param_importances{suffix}.png": lambda s, target=target, objective=objective: vis.plot_param_importances(
                s, evaluator=_importance_evaluator(), target=target, target_name=objective
            ),
            f"parallel_coordinate{suffix}.png": lambda s, target=target, objective=objective: (
                vis.plot_parallel_coordinate(s, target=target, target_name=objective)
            ),
        }
        for name, make in makers.items():
            try:
                ax = make(study)
                fig = (ax.flat[0] if isinstance(ax, np.ndarray) else ax).figure
                fig.set_size_inches(10, 5.5)
                fig.tight_layout()
                files.atomic_save_figure(fig, Path(out) / name)
            except Exception as err:  # Optuna refuses some plots of few trials; the search's numbers stand
                plt.close("all")
                notes.append(f"{name} not drawn: {(str(err).splitlines() or [type(err).__name__])[0][:200]}")
    return notes
