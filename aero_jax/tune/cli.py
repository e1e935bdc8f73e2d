"""``python -m aero_jax.tune SPEC.toml``: a hyperparameter search whose batches each train as one program.

    python -m aero_jax.tune baseline_dead_zone_1V           # an example of aero_jax/tune/examples/
    python -m aero_jax.tune my_search.toml --out /tmp/search
    python -m aero_jax.tune my_search.toml --out /tmp/search --resume   # after Ctrl-C or a crash
    python -m aero_jax.tune my_search.toml --out /tmp/search --rerun 15,33   # those trials as rerun.toml
    python -m aero_jax.tune --list
    python -m aero_jax.tune S.toml --out /shared/s --worker --storage journal:/shared/s.journal   # on each host
    python -m aero_jax.tune S.toml --out /shared/s --worker --storage postgresql://me@db:5432/optuna

The file names a formulation (a preset with overrides, optionally a plant file), a space over
PPO's fields and the formulation's and plant's knobs, one or several objectives over S seeds per
trial and K trials per batch (``aero_jax.tune.spec``). Optuna (TPE, NSGA-II or random sampling,
``pip install aero_jax[tune]``) asks K trials; their K x S runs train as one sweep
(``python -m aero_jax.sweep``'s trainer and files, checkpointed by chunk); each trial's objectives,
the means over its seeds, are told back. The study lives in ``--out/optuna.db`` (Optuna's SQLite
storage) beside the batches, or in ``--storage``; ``--resume`` skips the finished batches and
continues the running one from its checkpoint; ``--worker`` starts or joins a search that several
processes run, each claiming a batch at a time. Outputs (``--out``, default ``results/tuning/NAME/``):
``trials.csv``, ``best.toml`` (the best configurations, or the Pareto front's members, as a sweep
file to rerun at more seeds), with several objectives ``pareto.csv`` and ``pareto.png``,
``importances.json``, Optuna's optimization history, parameter importances and parallel
coordinates (``*.png``). docs/tuning.md has the whole story.

A bad file (an unknown field or objective, a range outside a field's valid range, a trial count
that does not fill the last batch) is one line and exit status 2, before anything compiles.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

DEFAULT_RESULTS = Path("results") / "tuning"
EXIT_STOPPED = 3
"""Exit status after a stop by ``AERO_JAX_STOP_AFTER_CHUNKS`` (as ``python -m aero_jax.sweep``)."""


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m aero_jax.tune",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("spec", nargs="?", help="a search file (.toml) or the name of an example")
    p.add_argument("--list", action="store_true", help="list the example searches")
    p.add_argument("--out", type=Path, help="the search's directory (default results/tuning/NAME/)")
    p.add_argument("--resume", action="store_true", help="continue the search in --out")
    p.add_argument(
        "--max-parallel",
        type=int,
        metavar="N",
        help="train at most this many runs of a batch at once (as python -m aero_jax.sweep)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip Optuna's plots")
    p.add_argument(
        "--rerun",
        metavar="N[,M...]",
        help="write --out/rerun.toml for these completed trials (as best.toml for the front) and exit; trains nothing",
    )
    p.add_argument(
        "--storage",
        metavar="URL",
        help="the Optuna study's storage: an RDB URL (postgresql://USER@HOST:PORT/DB, sqlite:///FILE.db) "
        "or journal:FILE (Optuna's journal file on a shared filesystem); default --out/optuna.db",
    )
    p.add_argument(
        "--worker",
        action="store_true",
        help="one of several workers of one search in --out: start it or join it, claim a batch at a "
        "time (a killed worker's batch is continued by the next claim); no --resume needed",
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    dist = p.add_argument_group(
        "one batch over several processes (hosts), as python -m aero_jax.sweep; SLURM and "
        "Open MPI launches are detected without these"
    )
    dist.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0 and a free port there")
    dist.add_argument("--num-processes", type=int, metavar="N", help="how many processes take part")
    dist.add_argument("--process-id", type=int, metavar="I", help="this process's id, 0 to N-1 (0 writes the files)")
    return p.parse_args(argv)


def _list_examples() -> str:
    from aero_jax.tune import spec as tune_spec

    lines = []
    for name in tune_spec.available_examples():
        try:
            s = tune_spec.load(name)
            lines.append(
                f"{name}: {s.preset}, {s.n_trials} trials x {s.seeds} seeds x {s.total_timesteps:,} steps, "
                f"{s.trials_per_batch} per batch, objective{'s' if s.multi else ''} {', '.join(s.objectives)} -- "
                f"{s.description}"
            )
        except ValueError as err:
            lines.append(f"{name}: INVALID: {err}")
    return "\n".join(lines)


def _stop_after_chunks() -> int | None:
    """The sweep's testing hook (:func:`aero_jax.sweep.cli.stop_after_chunks`), as a ConfigError."""
    from aero_jax.config import ConfigError
    from aero_jax.sweep.cli import stop_after_chunks

    try:
        return stop_after_chunks()
    except ValueError as err:
        raise ConfigError(str(err)) from None


def _configure_devices(spec, max_parallel: int | None, setup=None) -> None:
    """The XLA host device count for a batch's runs (each process's share), set before JAX
    starts a backend; then the processes joined (several processes train one batch)."""
    from aero_jax.sweep import parallel

    runs = spec.runs_per_batch
    processes = parallel.expected_process_count(setup)
    at_once = max_parallel or parallel.default_runs_at_once(runs, processes=processes)
    parallel.configure_host_devices(parallel.default_host_devices(-(-min(runs, at_once) // processes)))
    parallel.maybe_initialize_distributed(setup)


def _check_budget(spec) -> None:
    """A batch's budget refused before anything is written, as the sweep refuses it
    (``total_timesteps = 10**15``: terabytes of metrics)."""
    from aero_jax.sweep import runner
    from aero_jax.sweep import spec as sweep_spec

    raw = {
        "sweep": {"seeds": spec.seeds, "total_timesteps": spec.total_timesteps, "eval_freq": spec.eval_freq},
        "ppo": {k: v for k, v in spec.ppo.items()},
        "arms": {"a": {"preset": spec.preset}},
    }
    probe = sweep_spec.from_table(raw, spec.path, spec.name).resolve()
    runner.check_host_memory(probe, spec.runs_per_batch, probe.config.n_iterations)


def _write_rerun(spec, out: Path, numbers_text: str, storage: str | None, fingerprint: dict) -> int:
    """``--rerun N,M``: the trials as ``rerun.toml`` beside the search's ``best.toml``."""
    from aero_jax.config import ConfigError
    from aero_jax.store import files
    from aero_jax.tune import outputs, search

    try:
        numbers = [int(x) for x in numbers_text.split(",") if x.strip()]
    except ValueError:
        numbers = []
    if not numbers or min(numbers) < 0:
        raise ConfigError(f"--rerun {numbers_text!r}: expected trial numbers separated by commas, e.g. 15,33")
    if not (out / search.RECORD_FILE).is_file():
        raise ConfigError(f"--out {out}: no search there to rerun trials of")
    s = search._Search(spec, out, storage, lambda text: print(f"[tune {spec.name}] {text}", file=sys.stderr))
    search.prepare_out(s, resume=True, fingerprint=fingerprint)  # refuses another search's directory
    table = outputs.rows(spec, out, s.study())
    texts = outputs.rerun_tomls(spec, out, table, numbers)
    for name, text in texts.items():
        files.atomic_write_text(out / name, text)
        print(f"wrote {out / name}: python -m aero_jax.sweep {out / name} --out {out / name[:-5]}")
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.list:
        print(_list_examples())
        return 0
    if not args.spec:
        print("error: give a search file or the name of an example (see --list)", file=sys.stderr)
        return 2
    if args.worker and args.resume:
        print("error: --worker starts or joins the search in --out: drop --resume", file=sys.stderr)
        return 2
    if args.max_parallel is not None and args.max_parallel < 1:
        print(f"error: --max-parallel {args.max_parallel} must be >= 1", file=sys.stderr)
        return 2
    from aero_jax.config import ConfigError
    from aero_jax.store.checkpointer import CheckpointError
    from aero_jax.store.files import FileFormatError
    from aero_jax.sweep.lock import LockedError
    from aero_jax.sweep.parallel import DistributedError

    out = None
    created = False
    try:
        try:
            import optuna  # noqa: F401 - the search's one optional dependency
        except ImportError:
            raise ConfigError(
                "python -m aero_jax.tune needs Optuna: pip install 'aero_jax[tune]' (or pip install optuna)"
            ) from None
        from aero_jax.tune import spec as tune_spec

        stop = _stop_after_chunks()
        from aero_jax.sweep import parallel

        setup = parallel.distributed_setup(args.coordinator, args.num_processes, args.process_id)
        spec = tune_spec.load(args.spec)
        _configure_devices(spec, args.max_parallel, setup)
        import jax

        if jax.config.jax_enable_x64:
            raise ConfigError("JAX_ENABLE_X64 is on: the study computes in float32 (as SB3's torch does); unset it")
        spec.check_formulation()
        _check_budget(spec)
        fingerprint = spec.fingerprint()
        from aero_jax.sweep.lock import OutputLock
        from aero_jax.tune import search

        out = args.out or DEFAULT_RESULTS / spec.name
        if args.rerun is not None:
            return _write_rerun(spec, out, args.rerun, args.storage, fingerprint)
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out}: exists and is not a directory")
        main_process = parallel.is_main_process()
        if main_process:
            created = not out.exists()
            out.mkdir(parents=True, exist_ok=True)
        # One process (no --worker) holds the directory for its life; workers take it to claim.
        with OutputLock(out) if main_process and not args.worker else contextlib.nullcontext():
            finished = search.run_search(
                spec,
                out,
                resume=args.resume,
                stop_after_chunks=stop,
                max_parallel=args.max_parallel,
                plots=not args.no_plots,
                storage=args.storage,
                worker=args.worker,
                fingerprint=fingerprint,
            )
        return 0 if finished else EXIT_STOPPED
    except (ConfigError, FileFormatError, CheckpointError, LockedError, DistributedError) as err:
        if args.debug:
            raise
        if created and out is not None and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # a refused search leaves nothing behind
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        where = f": --resume continues it (python -m aero_jax.tune {args.spec} --out {out} --resume)" if out else ""
        print(f"\ninterrupted{where}", file=sys.stderr)
        return 130
    except OSError as err:
        if args.debug:
            raise
        trained = out is not None and out.is_dir() and any(out.glob("batch_*/*/checkpoint/latest.json"))
        then = (
            "--resume continues from what was checkpointed"
            if trained
            else "nothing was checkpointed: fix the cause and rerun"
        )
        print(
            f"error: {err.filename or out}: {err.strerror or err}; {then} (--debug shows the traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
