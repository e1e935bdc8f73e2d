"""A finished sweep's files, each written atomically, ``manifest.json`` last.

``policies/`` and ``policies.json`` (every run's final policy), ``metrics.npz`` (training
curves, evaluations, final metrics), ``table.csv|md|tex`` (Table 2's layout and its
uncertainty), ``intervals.png`` (the 95 % intervals), ``curves.png``
(Fig. 2), ``eval_trace.png`` (Fig. 3), ``manifest.json`` (what was run, where, how long).
:func:`write_tables` is shared with :mod:`aero_jax.analysis.rerender`, which rewrites the tables
of a finished study from its files.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import numpy as np

from aero_jax.learner import policy_files, ppo
from aero_jax.store import files, provenance
from aero_jax.sweep import parallel, report
from aero_jax.task import figures

MANIFEST = "manifest.json"
"""Written last: its presence marks a complete output set."""
INTERVALS = "intervals.png"
"""The interval figure of a study's table (written by the sweep and by ``rerender``)."""
TRACE_ARM = "new_setting+action_penalty"
"""The arm whose seed-0 policy ``eval_trace.png`` shows (the last arm when the sweep has none)."""


def write_outputs(result, out: Path, extra_rows: list[dict] | None = None) -> None:
    """All of a finished sweep's files; ``manifest.json`` last.

    With several processes every process calls this: the policies are saved first, by an orbax
    save every process takes part in (``policy_files.save_policies(..., writer=)``), then
    process 0 alone writes the rest and the others return.
    """
    out = Path(out)
    spec = result.spec
    writer = parallel.is_main_process()
    policy_files.save_policies(
        out,
        jax.tree.map(result.per_arm, result.final_params),
        spec.arm_names,
        {
            a.name: {
                "preset": a.preset,
                "overrides": a.overrides,
                **({"randomize": a.randomize} if a.randomize else {}),
            }
            for a in spec.arms
        },
        spec.seeds,
        result.config.hidden,
        writer=writer,
    )
    if not writer:
        return
    _write_metrics(result, out)
    stats = report.arm_stats(result)
    write_tables(out, stats, extra_rows or [])
    write_interval_figure(out, stats)
    write_figures(result, out)
    _write_manifest(result, out, extra_rows or [])


def _write_metrics(result, out: Path) -> None:
    """``metrics.npz``: ``[arms, seeds, ...]`` arrays, the evaluation columns only for curves."""
    m = result.metrics
    eval_cols = np.asarray(m.eval_step)[0] >= 0
    files.atomic_savez(
        out / "metrics.npz",
        arms=np.asarray(result.spec.arm_names),
        seeds=np.arange(result.spec.seeds),
        eval_steps=np.asarray(m.eval_step)[0, eval_cols],
        deviation=result.per_arm(np.asarray(m.eval_deviation)[:, eval_cols]),
        voltage=result.per_arm(np.asarray(m.eval_voltage)[:, eval_cols]),
        crashed=result.per_arm(np.asarray(m.eval_crashed)[:, eval_cols]),
        final_deviation=result.per_arm(result.final_eval.deviation_deg),
        final_voltage=result.per_arm(result.final_eval.voltage),
        rise_time=result.per_arm(result.segments.rise_time),
        overshoot=result.per_arm(result.segments.overshoot),
        steady_state_error=result.per_arm(result.segments.steady_state_error),
        generalization=result.per_arm(result.generalization),
        diverged_at=result.per_arm(result.diverged_at),
        **{
            f"train_{k}": result.per_arm(getattr(m, k))
            for k in (
                "policy_loss",
                "value_loss",
                "entropy",
                "approx_kl",
                "clip_fraction",
                "rollout_reward",
                "rollout_voltage",
                "episodes",
                *ppo.LOGGED_FIELDS,  # SB3's rollout/ep_*_mean, train/{loss, explained_variance, std}
            )
        },
    )


def write_tables(out: Path, stats: list[report.ArmStats], extra_rows: list[dict], check: bool = False) -> list[str]:
    """``table.csv|md|tex`` from the per-arm statistics; the names of the tables that differ(ed)
    from what ``out`` holds (with ``check``, nothing is written)."""
    changed = []
    for name, text in report.table_texts(stats, extra_rows).items():
        path = Path(out) / name
        if not path.is_file() or path.read_text() != text:
            changed.append(name)
            if not check:
                files.atomic_write_text(path, text)
    return changed


def write_interval_figure(out: Path, stats: list[report.ArmStats]) -> None:
    """``intervals.png``: every arm's 95 % intervals (:func:`report.plot_intervals`)."""
    report.plot_intervals(report.table_rows(stats), Path(out) / INTERVALS)


def write_figures(result, out: Path) -> None:
    """``curves.png`` (every arm's curve) and ``eval_trace.png`` (:data:`TRACE_ARM`'s seed 0)."""
    arms = result.spec.arm_names
    report.plot_curves(result, out / "curves.png")
    trace_arm = TRACE_ARM if TRACE_ARM in arms else arms[-1]
    r = arms.index(trace_arm) * result.spec.seeds  # seed 0 of that arm
    trace = jax.tree.map(lambda x: x[r], result.final_trace)
    dev, volt = float(result.final_eval.deviation_deg[r]), float(result.final_eval.voltage[r])
    figures.plot_trace(
        trace,
        out / "eval_trace.png",
        f"{trace_arm}, seed 0, final policy: {dev:.2f}° mean deviation, {volt:.2f} V mean |V|",
    )


def _manifest_record(result, out: Path, extra_rows: list[dict]) -> dict:
    """What ``manifest.json`` holds: the sweep as run (arms, seeds, PPO, overrides, the
    configuration hash and its parts), its layout and timings, and the provenance."""
    spec, config = result.spec, result.config
    diverged = [
        {"arm": spec.arm_names[i // spec.seeds], "seed": int(i % spec.seeds), "step": int(s)}
        for i, s in enumerate(result.diverged_at)
        if s >= 0
    ]
    return {
        "sweep": spec.name,
        "sweep_file": spec.spec.display_path(out),
        "config_hash": spec.config_hash(result.layout),
        "hash_parts": spec.hash_parts_with(result.layout),
        "layout": result.layout,
        "chunk_wall_s": result.chunk_s,
        "chunk_iterations": min(spec.spec.chunk_iterations, config.n_iterations),
        "arms": {a.name: a.as_dict() for a in spec.arms},
        "seeds": spec.seeds,
        "overrides_for_every_arm": spec.spec.global_overrides,
        "reference_rows": list(extra_rows),  # the table's rows that are not arms (rerender reads them)
        "steps_per_run": config.steps_per_run,
        "iterations": config.n_iterations,
        "eval_freq": config.eval_freq,
        "ppo": dataclasses.asdict(config),
        "device": result.device,
        "compile_s": round(result.compile_s, 2),
        "compile_and_first_chunk_s": round(result.compile_s + (result.chunk_s[0] if result.chunk_s else 0.0), 2),
        "wall_s": round(result.wall_s, 2),
        **provenance.record(),
        "diverged_runs": diverged,
    }


def _write_manifest(result, out: Path, extra_rows: list[dict]) -> None:
    files.atomic_write_json(Path(out) / MANIFEST, _manifest_record(result, out, extra_rows))


def over_directories(dirs, rewrite, check: bool, errors: tuple, words: tuple[str, str, str]) -> int:
    """Run ``rewrite(dir, check=check) -> [changed names]`` on each directory on its own (one that
    fails stops no other), print one line each; the exit status of ``rerender`` and ``upgrade``: 2
    when a directory failed (``errors``), 1 with ``check`` when something would change, else 0.
    ``words``: (would change, changed, current)."""
    stale = failed = 0
    for out in dirs:
        try:
            changed = rewrite(out, check=check)
        except errors as err:
            print(f"error: {err}", file=sys.stderr)
            failed += 1
            continue
        stale += bool(changed)
        print(f"{out}: {', '.join(changed)} {words[0] if check else words[1]}" if changed else f"{out}: {words[2]}")
    return 2 if failed else (1 if check and stale else 0)
