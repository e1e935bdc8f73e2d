"""``python -m aero_jax.sweep NAME|PATH``: a study of arms x seeds in one compiled program.

    python -m aero_jax.sweep ablations                 # the paper's Table 2 -> results/ablations/
    python -m aero_jax.sweep smoke --out /tmp/smoke    # 2 arms x 2 seeds x 3 rollouts
    python -m aero_jax.sweep ablations --arms baseline,new_setting --seeds 3 --steps 200000
    python -m aero_jax.sweep ablations --resume        # continue after Ctrl-C or a crash
    python -m aero_jax.sweep --list

Several processes (hosts), each with its own devices, train one sweep over a global mesh:

    python -m aero_jax.sweep ablations --coordinator 10.0.0.1:1234 --num-processes 2 --process-id 0
    python -m aero_jax.sweep ablations --coordinator 10.0.0.1:1234 --num-processes 2 --process-id 1
    srun python -m aero_jax.sweep ablations           # SLURM or Open MPI: detected, no flags needed

Every process must see the same ``--out`` directory (a shared filesystem, as orbax assumes);
process 0 holds its lock and writes every file, the others write nothing. ``AERO_JAX_DISTRIBUTED=1``
asks JAX to detect the cluster, ``AERO_JAX_DISTRIBUTED=0`` runs one process whatever the environment.

Outputs (in ``--out``, default ``results/NAME/``): ``metrics.npz``, ``table.csv``, ``table.md``,
``table.tex``, ``curves.png``, ``eval_trace.png``, ``manifest.json``, ``policies/`` with
``policies.json`` (``aero_jax.learner.policy_files.load_policy``). Every file is written atomically, and
only after training finished; until then ``checkpoint/`` holds the resumable state.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import os
import shutil
import sys
from pathlib import Path

from aero_jax.sweep import parallel

DEFAULT_RESULTS = Path("results")
"""Default parent of a sweep's output directory: ./results/NAME under the current directory."""
STOP_ENV = "AERO_JAX_STOP_AFTER_CHUNKS"
"""Testing hook: stop (as if interrupted, checkpoint committed) after this many chunks."""
EXIT_STOPPED = 3
"""Exit status after a stop by :data:`STOP_ENV`."""
_FAILED = 9  # a process's code when it stopped before the processes agreed to run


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
    p.add_argument("--set", action="append", metavar="FIELD=VALUE", default=[],
                   help="override an environment field (formulation or plant) for every arm, or a PPO "
                        "field for the sweep; repeatable (e.g. --set dead_zone=1.0 --set learning_rate=1e-4)")
    p.add_argument("--plant", type=Path, metavar="FILE.toml",
                   help="a plant-override file ([plant] table, e.g. from python -m aero_jax.identify) "
                        "applied to every arm")
    p.add_argument("--max-parallel", type=_positive,
                   help="train at most this many runs at once (default: all on an accelerator; on a CPU "
                        "host up to 25 per host device, in equal groups: 150 runs on 2 cores at once, 300 as 2 x 150)")
    p.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    p.add_argument("--host-devices", type=_positive, default=None,
                   help="CPU only: XLA host devices to split the runs over (default: up to three per "
                        "core, as many as the runs need); with several processes, per process")
    dist = p.add_argument_group("several processes (hosts); SLURM and Open MPI launches are detected without these")
    dist.add_argument("--coordinator", metavar="HOST:PORT",
                      help="address of process 0 and a free port there, the same for every process")
    dist.add_argument("--num-processes", type=_positive, metavar="N", help="how many processes take part")
    dist.add_argument("--process-id", type=_natural, metavar="I", help="this process's id, 0 to N-1 (0 writes the outputs)")
    dist.add_argument("--heartbeat-timeout", type=_positive, metavar="S", default=parallel.HEARTBEAT_TIMEOUT_S,
                      help="seconds without a heartbeat after which JAX counts a process as dead (default "
                           "%(default)s, JAX's): a death during a checkpoint save ends the others only then; "
                           "one during training ends them at once")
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


def write_outputs(result, out: Path, extra_rows: list[dict] | None = None) -> None:
    """All of a finished sweep's files, each written atomically; ``manifest.json`` last.

    With several processes every process calls this: the policies are saved first, by an orbax
    save every process takes part in (``policy_files.save_policies(..., writer=)``), then
    process 0 alone writes the rest and the others return.
    """
    import jax
    import numpy as np

    from aero_jax.learner import policy_files
    from aero_jax.store import files, provenance
    from aero_jax.sweep import report
    from aero_jax.task import figures

    out = Path(out)
    arms = result.spec.arm_names
    policies = jax.tree.map(result.per_arm, result.final_params)
    writer = parallel.is_main_process()
    policy_files.save_policies(out, policies, arms,
                             {a.name: {"preset": a.preset, "overrides": a.overrides} for a in result.spec.arms},
                             result.spec.seeds, result.config.hidden, writer=writer)
    if not writer:
        return
    m = result.metrics
    eval_cols = np.asarray(m.eval_step)[0] >= 0
    files.atomic_savez(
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
    for name, text in report.table_texts(report.arm_stats(result), extra_rows or []).items():
        files.atomic_write_text(out / name, text)

    report.plot_curves(result, out / "curves.png")
    trace_arm = "new_setting+action_penalty" if "new_setting+action_penalty" in arms else arms[-1]
    a = arms.index(trace_arm)
    r = a * result.spec.seeds  # seed 0 of that arm
    trace = jax.tree.map(lambda x: x[r], result.final_trace)
    dev = float(result.final_eval.deviation_deg[r])
    volt = float(result.final_eval.voltage[r])
    figures.plot_trace(trace, out / "eval_trace.png",
                       f"{trace_arm}, seed 0, final policy: {dev:.2f}° mean deviation, {volt:.2f} V mean |V|")

    diverged = [{"arm": arms[i // result.spec.seeds], "seed": int(i % result.spec.seeds), "step": int(s)}
                for i, s in enumerate(result.diverged_at) if s >= 0]
    files.atomic_write_json(out / "manifest.json", {
        "sweep": result.spec.name, "sweep_file": result.spec.display_path(out),
        "config_hash": result.spec.config_hash(result.layout), "layout": result.layout,
        "chunk_wall_s": result.chunk_s, "chunk_iterations": min(result.spec.chunk_iterations, result.config.n_iterations),
        "arms": {a.name: a.as_dict() for a in result.spec.arms}, "seeds": result.spec.seeds,
        "overrides_for_every_arm": result.spec.global_overrides,
        "reference_rows": list(extra_rows or []),  # the table's rows that are not arms (rerender reads them)
        "steps_per_run": result.config.steps_per_run, "iterations": result.config.n_iterations,
        "eval_freq": result.config.eval_freq, "ppo": dataclasses.asdict(result.config),
        "device": result.device, "compile_and_first_chunk_s": round(result.compile_s, 2),
        "wall_s": round(result.wall_s, 2), **provenance.record(), "diverged_runs": diverged,
    })


def _exit_now(code: int) -> None:
    """Exit without Python's shutdown: with a process of the group gone, ``jax.distributed``'s
    exit handler waits in a shutdown barrier for it until the heartbeat timeout (100 s) and then
    aborts this process with a fatal log. The lock and every file are closed by now."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _os_error(err: OSError, out: Path | None, who: str, debug: bool, owes_agreement: bool) -> int:
    """A failed file operation (a full disk, a permission): one line, exit status 1."""
    if debug:
        raise err
    hint = " (the disk is full)" if err.errno == errno.ENOSPC else ""
    print(f"error: {who}{err.filename or out}: {err.strerror or err}{hint}; what was checkpointed is intact: "
          f"fix the cause and rerun with --resume (--debug shows the traceback)", file=sys.stderr)
    if owes_agreement:
        parallel.gather_codes(_FAILED)
    return 1


def _at_least(low: int):
    """argparse type: an integer >= ``low``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{value} must be >= {low}")
        return value
    return parse


_positive, _natural = _at_least(1), _at_least(0)


def _stop_after_chunks() -> int | None:
    """:data:`STOP_ENV` as a count of chunks, None when unset; ValueError (one line) otherwise."""
    text = os.environ.get(STOP_ENV, "").strip()
    if not text:
        return None
    if not text.isdigit() or int(text) < 1:
        raise ValueError(f"{STOP_ENV}={text!r}: give a number of chunks >= 1, or unset it")
    return int(text)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.list:
        print(list_sweeps())
        return 0
    if not args.sweep:
        print("error: give a sweep name or path (see --list)", file=sys.stderr)
        return 2
    if args.resume and args.force:
        print("error: --resume continues a run and --force deletes it: give one", file=sys.stderr)
        return 2
    try:
        setup = parallel.distributed_setup(args.coordinator, args.num_processes, args.process_id)
        stop_after = _stop_after_chunks()
    except ValueError as err:  # parallel.DistributedError is one
        print(f"error: {err}", file=sys.stderr)
        return 2
    from aero_jax.sweep import spec as sweep_config  # imports JAX; the backends start later, at the first array

    devices = args.host_devices
    runs = sweep_config.planned_runs(args.sweep, args.arms.split(",") if args.arms else None, args.seeds)
    if devices is None and runs:
        # Each process's share of the runs (all of them on one process).
        processes = parallel.expected_process_count(setup)
        at_once = args.max_parallel or parallel.default_runs_at_once(runs, processes=processes)
        share = -(-min(runs, at_once) // processes)
        devices = parallel.default_host_devices(share)
    parallel.configure_host_devices(devices)
    try:
        parallel.maybe_initialize_distributed(setup, heartbeat_timeout_s=args.heartbeat_timeout)
    except parallel.DistributedError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2

    from aero_jax.config import ConfigError
    from aero_jax.learner import policy_files
    from aero_jax.store import checkpointer, files, provenance
    from aero_jax.sweep import runner
    from aero_jax.sweep.lock import LockedError, OutputLock, describe

    main_process = parallel.is_main_process()
    n_processes = parallel.process_count()
    who = "" if n_processes == 1 else f"process {parallel.process_index()}/{n_processes}: "
    # Several processes agree once, after process 0 prepared --out, that all go on (or all
    # stop); a process that fails before that point still takes part in that agreement.
    owes_agreement = n_processes > 1
    out = None
    created = False
    try:
        spec = sweep_config.load(args.sweep).select(
            arms=args.arms.split(",") if args.arms else None, seeds=args.seeds, steps=args.steps,
        ).with_overrides(args.set, args.plant)
        out = args.out or DEFAULT_RESULTS / spec.name
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out}: exists and is not a directory")
        if main_process:
            created = not out.exists()
            out.mkdir(parents=True, exist_ok=True)
        # Only process 0 holds the lock and touches --out; the others only read checkpoints.
        with (OutputLock(out) if main_process else contextlib.nullcontext()) as lock:
            state = None
            if main_process:
                if lock.took_over_from:
                    print(f"[{spec.name}] took over a stale lock of {describe(lock.took_over_from)}", file=sys.stderr)
                for stale in files.remove_stale_temps(out, temp_dirs=(policy_files.STAGING_DIR,)):
                    print(f"[{spec.name}] removed {stale}, left by a killed write", file=sys.stderr)
                state = runner.prepare_out_dir(out, resume=args.resume, force=args.force)
            if owes_agreement:
                owes_agreement = False
                states = ("fresh", "resume", "complete")
                codes = parallel.gather_codes(states.index(state) if main_process else 0)
                if any(c == _FAILED for c in codes):
                    failed = ", ".join(str(i) for i, c in enumerate(codes) if c == _FAILED)
                    raise ConfigError(f"process(es) {failed} of {n_processes} stopped before training "
                                      f"(see their messages); nothing was trained")
                state = states[codes[0]]
            if state == "complete":
                if main_process:
                    print(f"[{spec.name}] {out} is complete already; nothing to resume", file=sys.stderr)
                return 0
            if main_process:
                print(f"[{spec.name}] {len(spec.arms)} arms x {spec.seeds} seeds x "
                      f"{spec.ppo_config().steps_per_run:,} steps on {runner.describe_devices()} -> {out}",
                      file=sys.stderr)
            result = runner.run_sweep(spec, out, resume=args.resume, max_parallel=args.max_parallel,
                                      stop_after_chunks=stop_after)
            if result is None:
                if main_process:
                    print(f"[{spec.name}] stopped after {stop_after} chunk(s) ({STOP_ENV}); the checkpoint in "
                          f"{out}/{runner.CHECKPOINT_DIR} is intact: continue with --resume", file=sys.stderr)
                return EXIT_STOPPED
            write_outputs(result, out, [dict(r) for r in spec.reference_rows])
            if not main_process:
                return 0  # process 0 wrote the outputs
            # manifest.json (written last) marks the outputs complete; the resumable state can go.
            shutil.rmtree(out / runner.CHECKPOINT_DIR, ignore_errors=True)
    except (ConfigError, checkpointer.CheckpointError, LockedError) as err:
        if created and out is not None and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # a refused run leaves nothing behind
        print(f"error: {who}{err}", file=sys.stderr)
        if owes_agreement:
            parallel.gather_codes(_FAILED)
        return 2
    except KeyboardInterrupt:
        has_ckpt = out is not None and (out / runner.CHECKPOINT_DIR / "latest.json").is_file()
        where = f"; the last checkpoint in {out}/{runner.CHECKPOINT_DIR} is intact: continue with --resume" \
            if has_ckpt else ("; it stopped before the first checkpoint: rerun (--force to clear the directory)"
                              if out is not None else "")
        print(f"\n{who}interrupted{where}", file=sys.stderr)
        return 130
    except (RuntimeError, TimeoutError) as err:
        # A collective between processes failed: JAX raises JaxRuntimeError (a RuntimeError)
        # when a device collective loses its peer, orbax a TimeoutError when its barrier does
        # (at the heartbeat timeout). Another process died or its host went away. One process
        # has no collectives (and a TimeoutError there is an OSError like any other).
        if n_processes == 1 and isinstance(err, TimeoutError):
            return _os_error(err, out, who, args.debug, owes_agreement)
        if n_processes == 1 or args.debug:
            raise
        cause = (str(err).strip().splitlines() or [type(err).__name__])[0][:200]
        has_ckpt = out is not None and (out / runner.CHECKPOINT_DIR / "latest.json").is_file()
        where = (f"; the last checkpoint in {out}/{runner.CHECKPOINT_DIR} is intact: start every process "
                 f"again with --resume") if has_ckpt else ""
        print(f"error: {who}the processes lost each other (another process stopped or its host went "
              f"away: {cause}){where}", file=sys.stderr)
        _exit_now(1)
    except OSError as err:
        code = _os_error(err, out, who, args.debug, owes_agreement)
        if n_processes > 1:
            # The others may be waiting for this process in a collective: Python's exit would
            # wait for them in jax.distributed's shutdown barrier. Gone, it ends their wait.
            _exit_now(code)
        return code
    print((out / "table.md").read_text())
    print(f"[{spec.name}] done in {result.wall_s:.0f} s, peak memory {provenance.peak_rss_gib():.2f} GiB; results in {out}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
