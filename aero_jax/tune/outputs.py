"""A search's files: ``trials.csv`` (every trial), ``best.toml`` (the best configurations as a
sweep to rerun at more seeds) and Optuna's own matplotlib plots, each written atomically."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from aero_jax.learner.ppo import PPOConfig
from aero_jax.store import files
from aero_jax.tune import batches
from aero_jax.tune.spec import OBJECTIVES, TuneSpec, arm_name, toml_key, toml_value

TRIALS_CSV = "trials.csv"
BEST_TOML = "best.toml"
PLOTS = ("optimization_history.png", "param_importances.png", "parallel_coordinate.png")
METRICS = ("final_deviation", "steps_to_4", "auc")


def fmt(v) -> str:
    return "failed" if v is None or not np.isfinite(v) else f"{v:.4g}"


def rows(spec: TuneSpec, out: Path, study) -> list[dict]:
    """One row per recorded trial: number, batch, program, state, objective (what Optuna was
    told), the objective per seed, the mean of every objective and the success rate, the params."""
    trials = {t.number: t for t in study.get_trials(deepcopy=False)}
    table = []
    for record in batches.batch_records(out):
        bdir = batches.batch_dir(out, record["batch"])
        values = batches.batch_values(spec, bdir, record)
        for e in record["trials"]:
            t, v = trials.get(e["number"]), values.get(e["number"])
            row = {"number": e["number"], "batch": record["batch"], "program": e["program"],
                   "state": t.state.name if t is not None else "MISSING",
                   "objective": t.value if t is not None and t.value is not None else None}
            for s in range(spec.seeds):
                row[f"{spec.objective}_seed_{s}"] = None if v is None else float(v[spec.objective][s])
            for k in METRICS:
                row[k] = None if v is None else float(np.mean(v[k]))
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


def ranked(table: list[dict]) -> list[dict]:
    """The completed trials, best first (ties by trial number)."""
    done = [r for r in table if r["state"] == "COMPLETE" and r["objective"] is not None]
    return sorted(done, key=lambda r: (r["objective"], r["number"]))


def best_line(table: list[dict]) -> str:
    top = ranked(table)
    if not top:
        return "none yet (no trial completed)"
    r = top[0]
    return f"trial {r['number']} {fmt(r['objective'])} ({', '.join(f'{k} {_cell(v)}' for k, v in r['_params'].items())})"


def _default_static(spec: TuneSpec, name: str):
    value = spec.ppo.get(name, getattr(PPOConfig(), name))
    return list(value) if isinstance(value, tuple) else value


def best_tomls(spec: TuneSpec, out: Path, table: list[dict]) -> dict[str, str]:
    """``{file name: text}``: the :attr:`TuneSpec.best` best trials as sweep files at
    ``best_seeds`` seeds from ``best_seed_offset`` (seeds the search did not train), each trial
    an arm against the formulation at the search's fixed PPO settings (untuned). Trials that
    differ in a static field cannot share a program: ``best.toml`` holds those of the best
    trial's static values, ``best_2.toml``... the others. With ``compare_with``, that preset
    untuned is the reference of every other arm (the searched preset untuned among them)."""
    top = ranked(table)[:spec.best]
    static = [p.name for p in spec.static_params]
    traced = [p.name for p in spec.traced_params]
    groups: dict[str, list[dict]] = {}
    for r in top:
        groups.setdefault(repr([r["_params"][k] for k in static]), []).append(r)
    texts = {}
    for i, members in enumerate(groups.values()):
        name = BEST_TOML if i == 0 else f"best_{i + 1}.toml"
        values = {k: members[0]["_params"][k] for k in static}
        untuned = all(values[k] == _default_static(spec, k) for k in static)
        trained = (f"seed {spec.seed_offset}" if spec.seeds == 1 else
                   f"seeds {spec.seed_offset}-{spec.seed_offset + spec.seeds - 1}")
        lines = [f"# The best {len(members)} of {len(table)} trials of the search {spec.name} ({spec.path}),",
                 f"# written by python -m aero_jax.tune. Objective {spec.objective}: {OBJECTIVES[spec.objective]}.",
                 f"# Each trial reruns at {spec.best_seeds} seeds from seed {spec.best_seed_offset} (the search "
                 f"trained {trained}):",
                 f"#   python -m aero_jax.sweep {Path(out) / name} --out {Path(out) / name[:-5]}", ""]
        if not untuned:
            lines[-1:] = ["# Its static PPO values differ from the search's fixed ones, so the untuned arm",
                          "# cannot train in this program: compare against a sweep of its own.", ""]
        lines += ["[sweep]", f"description = {toml_value(f'the best trials of the search {spec.name}')}",
                  f"seeds = {spec.best_seeds}", f"total_timesteps = {spec.total_timesteps}",
                  f"eval_freq = {spec.eval_freq}", f"chunk_iterations = {spec.chunk_iterations}",
                  f"seed_offset = {spec.best_seed_offset}", ""]
        fixed = {**spec.ppo, **values}
        if fixed:
            lines += ["[ppo]", *(f"{k} = {toml_value(v)}" for k, v in fixed.items()), ""]
        overrides = [f"overrides = {toml_value(spec.overrides)}"] if spec.overrides else []
        reference = None
        if untuned:  # the reference arms: compare_with's preset, the searched one, untuned
            for preset in ([spec.compare_with] if spec.compare_with else []) + [spec.preset]:
                lines += [f"[arms.{toml_key(preset)}]", f"preset = {toml_value(preset)}",
                          f"label = {toml_value(preset + ' untuned')}",
                          *([f"reference = {toml_value(reference)}"] if reference else []), *overrides, ""]
                reference = reference or preset
            reference = spec.compare_with or spec.preset
        for r in members:
            label = (f"trial {r['number']} ({spec.objective} {fmt(r['objective'])} at {spec.seeds} "
                     f"seed{'s' if spec.seeds > 1 else ''})")
            lines += [f"[arms.{toml_key(arm_name(spec, r['number']))}]",
                      f"preset = {toml_value(spec.preset)}", f"label = {toml_value(label)}"]
            if reference:
                lines.append(f"reference = {toml_value(reference)}")
            lines += overrides
            if traced:
                lines.append(f"ppo = {toml_value({k: r['_params'][k] for k in traced})}")
            lines.append("")
        texts[name] = "\n".join(lines)
    return texts


def write_tables(spec: TuneSpec, out: Path, study) -> list[dict]:
    """``trials.csv`` and the ``best*.toml`` files; the rows."""
    out = Path(out)
    table = rows(spec, out, study)
    files.atomic_write_text(out / TRIALS_CSV, trials_csv(table))
    texts = best_tomls(spec, out, table)
    for old in out.glob("best*.toml"):
        if old.name not in texts:
            old.unlink()
    for name, text in texts.items():
        files.atomic_write_text(out / name, text)
    return table


def write_plots(study, out: Path, target_name: str = "Objective Value") -> list[str]:
    """Optuna's optimization history, parameter importances and parallel coordinates (its
    matplotlib versions); a note for each that Optuna could not draw (too few trials)."""
    optuna = batches._optuna()
    plt = files.pyplot()  # the Agg backend, before Optuna imports pyplot
    from optuna.visualization import matplotlib as vis

    evaluator = getattr(optuna.importance, "PedAnovaImportanceEvaluator", None)
    makers = {
        "optimization_history.png": lambda s: vis.plot_optimization_history(s, target_name=target_name),
        "param_importances.png": lambda s: vis.plot_param_importances(
            s, evaluator=evaluator() if evaluator else None, target_name=target_name),
        "parallel_coordinate.png": lambda s: vis.plot_parallel_coordinate(s, target_name=target_name),
    }
    notes = []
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
