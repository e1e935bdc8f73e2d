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
``policies.json`` (``aero_jax.learner.policy_files.load_policy``), written atomically after training;
``progress.csv`` and ``tb/`` (TensorBoard) after every chunk (so they appear after the first one; a first
progress line with an ETA comes after the first iteration); ``checkpoint/`` the resumable state (a finished
sweep keeps its final step, so that ``--resume`` rewrites a lost output; delete it to save space).

Ctrl-C and SIGTERM (a scheduler's stop) print a line and leave the last checkpoint intact (``--resume``
continues from it); exit status 130 and 143.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import os
import signal
import sys
import threading
from pathlib import Path

from aero_jax.config import count
from aero_jax.sweep import parallel

# Everything that imports JAX is imported inside the functions below: XLA's host device count must be
# in XLA_FLAGS before JAX starts (parallel imports JAX lazily for the same reason).

DEFAULT_RESULTS = Path("results")
"""Default parent of a sweep's output directory: ./results/NAME under the current directory."""
STOP_ENV = "AERO_JAX_STOP_AFTER_CHUNKS"
"""Testing hook: stop (as if interrupted, checkpoint committed) after this many chunks."""
EXIT_STOPPED = 3
"""Exit status after a stop by :data:`STOP_ENV`."""
_FAILED = 9  # a process's code when it stopped before the processes agreed to run
QUIET_AFTER_INTERRUPT = False
"""Set by ``python -m aero_jax.sweep``: after a Ctrl-C, ignore further ones (in-process callers,
tests among them, keep their handler)."""
MAX_HOST_DEVICES_PER_CORE = 8
"""``--host-devices`` above this many per core only pads runs (the default is three)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line, ``PROG: error: MESSAGE (--help lists the options)``,
    exit status 2, instead of the whole usage block (the analysis commands use it too)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (--help lists the options)\n")


def parse_args(argv=None) -> argparse.Namespace:
    p = OneLineParser(
        prog="python -m aero_jax.sweep",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("sweep", nargs="?", help="a sweep name from sweeps/ or a path to a .toml file")
    p.add_argument("--list", action="store_true", help="list the sweeps and their arms")
    p.add_argument("--arms", help="comma-separated subset of the sweep's arms")
    p.add_argument("--seeds", type=int, help="seeds per arm (overrides the file)")
    p.add_argument("--steps", type=int, help="steps per run (rounded up to whole rollouts)")
    p.add_argument("--out", type=Path, help="output directory (default results/NAME/)")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.add_argument("--force", action="store_true", help="overwrite an existing output directory")
    p.add_argument(
        "--fallback",
        action="store_true",
        help="with --resume: when the newest checkpoint is damaged (or its latest.json deleted), "
        "resume from the newest intact one",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="FIELD=VALUE",
        default=[],
        help="override an environment field (formulation or plant) for every arm, or a PPO "
        "field for the sweep; repeatable (e.g. --set dead_zone=1.0 --set learning_rate=1e-4)",
    )
    p.add_argument(
        "--plant",
        type=Path,
        metavar="FILE.toml",
        help="a plant-override file ([plant] table, e.g. from python -m aero_jax.identify) applied to every arm",
    )
    p.add_argument(
        "--randomize-from",
        type=Path,
        metavar="FILE.toml",
        help="train every arm on plants drawn per episode from an identification's ranges "
        "(python -m aero_jax.identify's file: [plant] value +- K [identification.std]); "
        "needs --randomize-k",
    )
    p.add_argument(
        "--randomize-k",
        type=float,
        metavar="K",
        help="standard deviations each --randomize-from range spans on either side",
    )
    p.add_argument(
        "--max-parallel",
        type=_positive,
        help="train at most this many runs at once (default: all on an accelerator; on a CPU "
        "host up to 25 per host device, in equal groups: 150 runs on 2 cores at once, 300 as 2 x 150)",
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    p.add_argument(
        "--host-devices",
        type=_positive,
        default=None,
        help="CPU only: XLA host devices to split the runs over (default: up to three per "
        "core, as many as the runs need); with several processes, per process",
    )
    p.add_argument(
        "--layout",
        default="auto",
        type=_layout_option,
        metavar="auto|auto:bf16|default|fixed:DEVICES[,partitioner][,bf16]",
        help="CPU only: how the runs are laid out (aero_jax.sweep.layout). auto (default): a study large "
        "enough times the candidate layouts once and caches the fastest (small ones take the "
        "default rule); auto:bf16 lets bf16 hidden dots compete (they change the numbers); "
        "default: three host devices per core, per-device program; a resume keeps its recorded one",
    )
    dist = p.add_argument_group("several processes (hosts); SLURM and Open MPI launches are detected without these")
    dist.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="address of process 0 and a free port there, the same for every process",
    )
    dist.add_argument("--num-processes", type=_positive, metavar="N", help="how many processes take part")
    dist.add_argument(
        "--process-id", type=_natural, metavar="I", help="this process's id, 0 to N-1 (0 writes the outputs)"
    )
    dist.add_argument(
        "--heartbeat-timeout",
        type=_positive,
        metavar="S",
        default=parallel.HEARTBEAT_TIMEOUT_S,
        help="seconds without a heartbeat after which JAX counts a process as dead (default "
        "%(default)s, JAX's): a death during a checkpoint save ends the others only then; "
        "one during training ends them at once",
    )
    return p.parse_args(argv)


def list_sweeps() -> str:
    from aero_jax.sweep import spec as sweep_config

    lines = []
    for name in sweep_config.available_sweeps():
        try:
            s = sweep_config.build(name).spec  # resolved: every value checked
            lines.append(
                f"{name}: {count(len(s.arms), 'arm')} x {count(s.seeds, 'seed')} x "
                f"{count(s.total_timesteps, 'step')}"
                f" -- {s.description}"
            )
            lines += [f"    {a.name}" + (f"  (vs {a.reference})" if a.reference else "") for a in s.arms]
        except ValueError as err:
            lines.append(f"{name}: INVALID: {err}")
    return "\n".join(lines)


def _exit_now(code: int) -> None:
    """Exit without Python's shutdown: with a process of the group gone, ``jax.distributed``'s
    exit handler waits in a shutdown barrier for it until the heartbeat timeout (100 s) and then
    aborts this process with a fatal log. The lock and every file are closed by now."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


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


def _layout_option(text: str) -> str:
    """argparse type: a ``--layout`` :func:`aero_jax.sweep.layout.parse` accepts (kept as text)."""
    from aero_jax.sweep import layout

    try:
        layout.parse(text)
    except layout.LayoutError as err:
        raise argparse.ArgumentTypeError(str(err).removeprefix(f"--layout {text!r}: ")) from None
    return text


def stop_after_chunks() -> int | None:
    """:data:`STOP_ENV` as a count of chunks, None when unset; ValueError (one line) otherwise."""
    text = os.environ.get(STOP_ENV, "").strip()
    if not text:
        return None
    if not text.isdigit() or int(text) < 1:
        raise ValueError(f"{STOP_ENV}={text!r}: give a number of chunks >= 1, or unset it")
    return int(text)


def _start(args) -> int | None:
    """Set up the processes and the XLA host devices; an exit status when that fails, else None.

    The host device count must be set before JAX starts a backend, so it comes from the sweep
    file's planned run count (read without JAX).
    """
    try:
        setup = parallel.distributed_setup(args.coordinator, args.num_processes, args.process_id)
        args.stop_after = stop_after_chunks()
    except ValueError as err:  # parallel.DistributedError is one
        print(f"error: {err}", file=sys.stderr)
        return 2
    from aero_jax.sweep import spec as sweep_config  # imports JAX; the backends start later, at the first array

    devices = args.host_devices
    set_by_flags = "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
    if devices is not None and set_by_flags:
        print(
            "error: --host-devices and XLA_FLAGS' --xla_force_host_platform_device_count both set the host "
            "device count: give one",
            file=sys.stderr,
        )
        return 2
    if devices is not None and devices > MAX_HOST_DEVICES_PER_CORE * (os.cpu_count() or 1):
        print(
            f"error: --host-devices {devices}: at most {MAX_HOST_DEVICES_PER_CORE} per core "
            f"({MAX_HOST_DEVICES_PER_CORE * (os.cpu_count() or 1)} here); more only pad the runs and cost time",
            file=sys.stderr,
        )
        return 2
    runs = sweep_config.planned_runs(args.sweep, args.arms.split(",") if args.arms is not None else None, args.seeds)
    args.layout_choice = args.layout_why = None
    if devices is None and not set_by_flags and parallel.expected_process_count(setup) == 1:
        from aero_jax.sweep import layout

        try:
            args.layout_choice, args.layout_why = layout.choose(args, runs, log=lambda m: print(m, file=sys.stderr))
        except (layout.LayoutError, RuntimeError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        devices = args.layout_choice.devices
    elif args.layout != "auto":
        print(
            f"error: --layout {args.layout}: --host-devices, XLA_FLAGS' device count or several processes "
            f"lay the runs out already: give one",
            file=sys.stderr,
        )
        return 2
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
    return _check_backend()


def _check_backend() -> int | None:
    """The JAX settings the study cannot run under, refused with one line (exit 2) before anything
    else starts a backend: 64-bit mode (the plant's scan carry is float32, and the numbers would
    not be the study's), a platform that is not there (``JAX_PLATFORMS=cuda`` on a CPU host)."""
    import jax

    if jax.config.jax_enable_x64:
        print(
            "error: JAX_ENABLE_X64 is on: the study computes in float32 (as SB3's torch does); unset it",
            file=sys.stderr,
        )
        return 2
    try:
        jax.devices()
    except Exception as err:  # RuntimeError for an unknown platform; jax 0.10 may assert instead
        cause = (str(err).strip().splitlines() or [type(err).__name__])[0][:200] or type(err).__name__
        print(
            f"error: JAX cannot start its backend ({cause}); check JAX_PLATFORMS "
            f"(now {os.environ.get('JAX_PLATFORMS', 'unset')!r}) and the installed jaxlib",
            file=sys.stderr,
        )
        return 2
    return None


class _Session:
    """One invocation's state that the failure handling needs: the output directory, whether
    this run created it, whether this process still owes the others the agreement to start."""

    def __init__(self):
        self.out: Path | None = None
        self.created = False
        self.n_processes = parallel.process_count()
        self.who = "" if self.n_processes == 1 else f"process {parallel.process_index()}/{self.n_processes}: "
        # Several processes agree once, after process 0 prepared --out, that all go on (or all
        # stop); a process that fails before that point still takes part in that agreement.
        self.owes_agreement = self.n_processes > 1

    def has_checkpoint(self) -> bool:
        from aero_jax.sweep import runner

        return self.out is not None and (self.out / runner.CHECKPOINT_DIR / "latest.json").is_file()

    def agree(self, state: str | None) -> str:
        """Every process learns process 0's state of ``--out``, or all stop together."""
        from aero_jax.config import ConfigError

        self.owes_agreement = False
        states = ("fresh", "resume", "complete")
        codes = parallel.gather_codes(states.index(state) if parallel.is_main_process() else 0)
        if any(c == _FAILED for c in codes):
            failed = ", ".join(str(i) for i, c in enumerate(codes) if c == _FAILED)
            raise ConfigError(
                f"process(es) {failed} of {self.n_processes} stopped before training "
                f"(see their messages); nothing was trained"
            )
        return states[codes[0]]


def _train(args, session: _Session) -> int:
    """Resolve the sweep, take the output directory's lock, train or resume, write the outputs.
    Raises what :func:`_failure` turns into an exit status."""
    from aero_jax.config import ConfigError
    from aero_jax.store import file_names, provenance
    from aero_jax.sweep import layout, lifecycle, out_dir, runner
    from aero_jax.sweep.lock import OutputLock, describe

    main_process = parallel.is_main_process()
    lay = getattr(args, "layout_choice", None)  # None: the default rule (a caller that built its own args)
    if lay is not None and lay.bf16:
        args.set = [*args.set, "precision=bf16"]
    program = lay.program if lay is not None else "per-device"
    sweep = layout.build_sweep(layout.build_options(args))
    try:  # an arm's name becomes tb/ARM/ and the tables' rows: refused before anything compiles
        file_names.check_names(sweep.spec.arm_names)
    except ValueError as err:
        raise ConfigError(f"{sweep.spec.path}: {err}") from None
    runner.check_host_memory(sweep, sweep.n_runs, sweep.config.n_iterations)  # before --out is touched
    out = session.out = args.out or DEFAULT_RESULTS / sweep.name
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    if out.is_symlink() and not out.exists():
        raise ConfigError(
            f"--out {out}: a symbolic link to {os.readlink(out)}, which does not exist; create that "
            f"directory or give --out another one"
        )
    if main_process and out_dir.foreign(out):  # before anything below --out is removed, stale temps included
        raise ConfigError(out_dir.describe_foreign(out, out_dir.foreign(out)))
    if main_process:
        session.created = not out.exists()
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as err:  # /proc/x, a read-only mount: input, before anything ran
            raise ConfigError(
                f"--out {out}: cannot create it ({err.strerror or err}); give --out a directory you can write"
            ) from None
    # Only process 0 holds the lock and touches --out; the others only read checkpoints.
    with OutputLock(out) if main_process else contextlib.nullcontext() as lock:
        state = None
        if main_process:
            if lock.took_over_from:
                print(f"[{sweep.name}] took over a stale lock of {describe(lock.took_over_from)}", file=sys.stderr)
            for stale in lifecycle.clear_stale(out):
                print(f"[{sweep.name}] removed {stale}, left by a killed write", file=sys.stderr)
            state = runner.prepare_out_dir(out, resume=args.resume, force=args.force)
        if session.owes_agreement:
            state = session.agree(state)
        if state == "complete":
            runner.check_finished(
                sweep, out, runner.plan(sweep, parallel.run_mesh(), args.max_parallel, program).layout
            )
            if main_process:
                print(
                    f"[{sweep.name}] {out} is complete already and of these settings; nothing to resume",
                    file=sys.stderr,
                )
            return 0
        if main_process and lay is not None and args.layout_why != layout.DEFAULT_RULE:
            print(f"[{sweep.name}] layout {lay.spec()}: {args.layout_why}", file=sys.stderr)
        if main_process:
            print(
                f"[{sweep.name}] {count(len(sweep.arms), 'arm')} x {count(sweep.seeds, 'seed')} x "
                f"{count(sweep.config.steps_per_run, 'step')} on {runner.describe_devices()} -> {out}",
                file=sys.stderr,
            )
        result = lifecycle.train(
            sweep,
            out,
            args.resume,
            args.max_parallel,
            args.stop_after,
            args.fallback,
            [dict(r) for r in sweep.spec.reference_rows],
            program=program,
        )
        if result is None:
            if main_process:
                print(
                    f"[{sweep.name}] stopped after {count(args.stop_after, 'chunk')} ({STOP_ENV}); the checkpoint in "
                    f"{out}/{runner.CHECKPOINT_DIR} is intact: continue with --resume",
                    file=sys.stderr,
                )
            return EXIT_STOPPED
        if not main_process:
            return 0  # process 0 wrote the outputs
    print((out / "table.md").read_text())
    print(
        f"[{sweep.name}] done in {result.wall_s:.0f} s, peak memory {provenance.peak_rss_gib():.2f} GiB; "
        f"results in {out}",
        file=sys.stderr,
    )
    return 0


def _failure(err: BaseException, args, session: _Session) -> int:
    """The one place a failure becomes one line and an exit status: 2 for input (nothing is left
    behind), 1 for a file or a lost process, 130 for Ctrl-C, 143 for SIGTERM. With several processes a process
    that still owes the agreement reports its failure to the others, and a lost peer or a
    failed file operation exits at once (:func:`_exit_now`): Python's exit would wait for the
    others in ``jax.distributed``'s shutdown barrier."""
    from aero_jax.config import ConfigError
    from aero_jax.store.checkpointer import CheckpointError
    from aero_jax.sweep import runner
    from aero_jax.sweep.lock import LockedError

    out, who, several = session.out, session.who, session.n_processes > 1
    ckpt_dir = f"{out}/{runner.CHECKPOINT_DIR}"
    if isinstance(err, (ConfigError, CheckpointError, LockedError)):
        if session.created and out is not None and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # a refused run leaves nothing behind
        print(f"error: {who}{err}", file=sys.stderr)
        if session.owes_agreement:
            parallel.gather_codes(_FAILED)
        return 2
    if isinstance(err, KeyboardInterrupt):
        if QUIET_AFTER_INTERRUPT:  # the entry point's: a second Ctrl-C now would tear the exit apart
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        where = (
            f"; the last checkpoint in {ckpt_dir} is intact: continue with --resume"
            if session.has_checkpoint()
            else (
                "; it stopped before the first checkpoint: rerun (--force to clear the directory)"
                if out is not None
                else ""
            )
        )
        terminated = isinstance(err, _Terminated)
        print(f"\n{who}{'terminated (SIGTERM)' if terminated else 'interrupted'}{where}", file=sys.stderr)
        return EXIT_TERMINATED if terminated else 130
    # A collective between processes failed: JAX raises JaxRuntimeError (a RuntimeError) when a
    # device collective loses its peer, orbax a TimeoutError when its barrier does (at the
    # heartbeat timeout), and parallel's own collectives raise PeerLost (a RuntimeError; gloo's
    # ValueError "Gloo AllGather failed ... Connection reset by peer" among them). One process
    # has no collectives (a TimeoutError there is an OSError).
    if (
        isinstance(err, parallel.PeerLost) or several and isinstance(err, (RuntimeError, TimeoutError))
    ) and not args.debug:
        cause = (str(err).strip().splitlines() or [type(err).__name__])[0][:200]
        where = (
            f"; the last checkpoint in {ckpt_dir} is intact: start every process again with --resume"
            if session.has_checkpoint()
            else ""
        )
        print(
            f"error: {who}the processes lost each other (another process stopped or its host went "
            f"away: {cause}){where}",
            file=sys.stderr,
        )
        _exit_now(1)
    if isinstance(err, OSError) and not args.debug:
        hint = " (the disk is full)" if err.errno == errno.ENOSPC else ""
        then = (
            "what was checkpointed is intact: fix the cause and rerun with --resume"
            if session.has_checkpoint()
            else "nothing was checkpointed: fix the cause and rerun"
        )
        print(
            f"error: {who}{err.filename or out}: {err.strerror or err}{hint}; {then} (--debug shows the traceback)",
            file=sys.stderr,
        )
        if session.owes_agreement:
            parallel.gather_codes(_FAILED)
        if several:
            _exit_now(1)  # the others may be waiting for this process in a collective
        return 1
    raise err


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
    if args.fallback and not args.resume:
        print("error: --fallback chooses the checkpoint a --resume continues from: give --resume too", file=sys.stderr)
        return 2
    code = _start(args)
    if code is not None:
        return code
    session = _Session()
    with _sigterm_as_ctrl_c():
        try:
            return _train(args, session)
        except (Exception, KeyboardInterrupt) as err:
            return _failure(err, args, session)


EXIT_TERMINATED = 128 + signal.SIGTERM  # 143, a shell's status for a process that SIGTERM ended


class _Terminated(KeyboardInterrupt):
    """SIGTERM (a scheduler's or ``kill``'s stop), raised where Ctrl-C's ``KeyboardInterrupt``
    would be and handled as it is (the checkpoint is committed atomically, so the last one is
    intact), with its own line and exit status :data:`EXIT_TERMINATED`."""


@contextlib.contextmanager
def _sigterm_as_ctrl_c():
    """While the sweep runs, SIGTERM raises :class:`_Terminated` (Python's default is to die at
    once, without the line, the lock released or the exit status a scheduler expects)."""

    def raise_terminated(signum, frame):
        raise _Terminated()

    if threading.current_thread() is not threading.main_thread():  # signals reach the main thread only
        yield
        return
    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
