"""``python -m aero_jax.sweep NAME|PATH``: a study of arms x seeds in one compiled program.

    python -m aero_jax.sweep ablations                 # the paper's Table 2 -> results/ablations/
    python -m aero_jax.sweep smoke --out /tmp/smoke    # 2 arms x 2 seeds x 3 rollouts
    python -m aero_jax.sweep ablations --arms baseline,new_setting --seeds 3 --steps 200000
    python -m aero_jax.sweep ablations --resume        # continue after Ctrl-C or a crash
    python -m aero_jax.sweep --list

Outputs (in ``--out``, default ``results/NAME/``): ``metrics.npz``, ``table.csv``, ``table.md``,
``table.tex``, ``curves.png``, ``eval_trace.png``, ``manifest.json``, ``policies/`` with
``policies.json`` (``aero_jax.sweep.checkpoint.load_policy``). Every file is written atomically, and
only after training finished; until then ``checkpoint/`` holds the resumable state.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import shutil
import sys
from importlib import metadata
from pathlib import Path

from aero_jax.sweep import parallel

REPO_RESULTS = Path(__file__).resolve().parent.parent / "results"
PACKAGES = ["jax", "jaxlib", "flax", "optax", "chex", "distrax", "numpy", "orbax-checkpoint", "matplotlib"]


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m aero_jax.sweep", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep", nargs="?", help="a sweep name from sweeps/ or a path to a .toml file")
    p.add_argument("--list", action="store_true", help="list the sweeps and their arms")
    p.add_argument("--arms", help="comma-separated subset of the sweep's arms")
    p.add_argument("--seeds", type=int, help="seeds per arm (overrides the file)")
    p.add_argument("--steps", type=int, help="steps per run (rounded up to whole rollouts)")
    p.add_argument("--out", type=Path, help="output directory (default results/NAME/)")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.add_argument("--force", action="store_true", help="overwrite an existing output directory")
    p.add_argument("--max-parallel", type=int, help="train at most this many runs at once")
    p.add_argument("--host-devices", type=int, default=None,
                   help="CPU only: XLA host devices to split the runs over (default: up to three per "
                        "core, as many as the runs need)")
    return p.parse_args(argv)


def list_sweeps() -> str:
    from aero_jax.sweep import spec as sweep_config

    lines = []
    for name in sweep_config.available_sweeps():
        try:
            s = sweep_config.load(name)
            lines.append(f"{name}: {len(s.arms)} arms x {s.seeds} seeds x {s.total_timesteps:,} steps"
                         f" -- {s.description}")
            lines += [f"    {a.name}" + (f"  (vs {a.reference})" if a.reference else "") for a in s.arms]
        except ValueError as err:
            lines.append(f"{name}: INVALID: {err}")
    return "\n".join(lines)


def package_versions() -> dict:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def peak_rss_gib() -> float:
    """This process's peak resident memory [GiB] so far (Linux reports ``ru_maxrss`` in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def extra_reference_rows() -> list[dict]:
    """Rows that are not arms of the sweep: classical controllers and the hardware-twin run."""
    rows = []
    try:
        from aero_jax.tools import classical

        for r in classical.reference_rows():
            rows.append({"arm": r["arm"], "deviation_mean": r.get("deviation"),
                         "voltage_mean": r.get("voltage"), "generalization_mean": r.get("generalization")})
    except ImportError:
        pass
    twin = REPO_RESULTS / "hardware_twin" / "summary.json"
    if twin.is_file():
        s = json.loads(twin.read_text())
        rows.append({"arm": s.get("arm", "hardware twin"), "seeds": 1,
                     "steps_to_4_mean": s.get("steps_to_4"), "deviation_mean": s.get("deviation"),
                     "voltage_mean": s.get("voltage")})
    return rows


def write_outputs(result, out: Path, extra_rows: list[dict] | None = None) -> None:
    """All of a finished sweep's files, each written atomically."""
    import numpy as np

    from aero_jax.sweep import checkpoint, report

    out = Path(out)
    m = result.metrics
    eval_cols = np.asarray(m.eval_step)[0] >= 0
    arms = result.spec.arm_names
    checkpoint.atomic_savez(
        out / "metrics.npz",
        arms=np.asarray(arms), seeds=np.arange(result.spec.seeds),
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
        **{f"train_{k}": result.per_arm(getattr(m, k)) for k in
           ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "rollout_reward",
            "rollout_voltage", "episodes")},
    )
    stats = report.arm_stats(result)
    rows = report.table_rows(stats)
    extra = extra_rows if extra_rows is not None else []
    checkpoint.atomic_write_text(out / "table.csv", report.to_csv(rows, extra))
    checkpoint.atomic_write_text(out / "table.md", report.to_markdown(rows, extra))
    checkpoint.atomic_write_text(out / "table.tex", report.to_latex(rows, extra))

    tmp = out / ".curves.png"
    report.plot_curves(result, tmp)
    tmp.replace(out / "curves.png")
    trace_arm = "new_setting+action_penalty" if "new_setting+action_penalty" in arms else arms[-1]
    a = arms.index(trace_arm)
    r = a * result.spec.seeds  # seed 0 of that arm
    import jax

    trace = jax.tree.map(lambda x: x[r], result.final_trace)
    dev = float(result.final_eval.deviation_deg[r])
    volt = float(result.final_eval.voltage[r])
    tmp = out / ".eval_trace.png"
    report.plot_trace(trace, tmp, f"{trace_arm}, seed 0, final policy: {dev:.2f}° mean deviation, {volt:.2f} V mean |V|")
    tmp.replace(out / "eval_trace.png")

    checkpoint.save_policies(out, jax.tree.map(result.per_arm, result.final_params), arms,
                             {a.name: {"preset": a.preset, "overrides": a.overrides} for a in result.spec.arms},
                             result.spec.seeds, result.config.hidden)
    diverged = [{"arm": arms[i // result.spec.seeds], "seed": int(i % result.spec.seeds), "step": int(s)}
                for i, s in enumerate(result.diverged_at) if s >= 0]
    checkpoint.atomic_write_json(out / "manifest.json", {
        "sweep": result.spec.name, "sweep_file": result.spec.path, "config_hash": result.spec.config_hash(),
        "arms": {a.name: a.as_dict() for a in result.spec.arms}, "seeds": result.spec.seeds,
        "steps_per_run": result.config.steps_per_run, "iterations": result.config.n_iterations,
        "eval_freq": result.config.eval_freq, "ppo": dataclasses.asdict(result.config),
        "device": result.device, "compile_and_first_chunk_s": round(result.compile_s, 2),
        "wall_s": round(result.wall_s, 2), "peak_rss_gib": round(peak_rss_gib(), 2),
        "packages": package_versions(),
        "platform": platform.platform(), "diverged_runs": diverged,
    })


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.list:
        print(list_sweeps())
        return 0
    if not args.sweep:
        print("error: give a sweep name or path (see --list)", file=sys.stderr)
        return 2
    from aero_jax.sweep import spec as sweep_config  # imports JAX; the backends start later, at the first array

    devices = args.host_devices
    runs = sweep_config.planned_runs(args.sweep, args.arms.split(",") if args.arms else None, args.seeds)
    if devices is None and runs and not parallel.distributed_requested():
        devices = parallel.default_host_devices(min(runs, args.max_parallel or runs))
    parallel.configure_host_devices(devices)
    parallel.maybe_initialize_distributed()

    from aero_jax.sweep import runner
    from aero_jax.config import ConfigError

    try:
        spec = sweep_config.load(args.sweep).select(
            arms=args.arms.split(",") if args.arms else None, seeds=args.seeds, steps=args.steps)
        out = args.out or REPO_RESULTS / spec.name
        if args.resume and (out / "manifest.json").is_file() and not (out / runner.CHECKPOINT_DIR).exists():
            print(f"[{spec.name}] {out} is complete already; nothing to resume", file=sys.stderr)
            return 0
        runner.prepare_out_dir(out, resume=args.resume, force=args.force)
        print(f"[{spec.name}] {len(spec.arms)} arms x {spec.seeds} seeds x "
              f"{spec.ppo_config().steps_per_run:,} steps on {runner.describe_devices()} -> {out}",
              file=sys.stderr)
        result = runner.run_sweep(spec, out, resume=args.resume, max_parallel=args.max_parallel)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ninterrupted: the last checkpoint in {out}/checkpoint is intact; continue with "
              f"--resume", file=sys.stderr)
        return 130
    write_outputs(result, out, extra_reference_rows())
    # The outputs are complete and atomic; the resumable state is no longer needed.
    shutil.rmtree(out / runner.CHECKPOINT_DIR, ignore_errors=True)
    print((out / "table.md").read_text())
    print(f"[{spec.name}] done in {result.wall_s:.0f} s, peak memory {peak_rss_gib():.2f} GiB; results in {out}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
