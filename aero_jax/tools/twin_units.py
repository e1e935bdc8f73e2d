"""``python -m aero_jax.tools.twin_units STUDY``: a study's policies on the numpy twin as other units.

    python -m aero_jax.tools.twin_units results/reference/randomization            # all seeds, all cores
    python -m aero_jax.tools.twin_units DIR --seeds 5 --jobs 2
    python -m aero_jax.tools.twin_units DIR --unit "heavy=--mismatch Jp=1.2" --unit "banded=--plant dz.toml"

The closest thing to a new Aero 2 this project has: each final policy (arm x seed) runs the
80 s profile through ``python -m aero_jax.hardware eval --backend sim --no-realtime`` -- the
twin's sensor noise, encoder quantisation and latency, its own integrator -- once per *unit*, a
named set of the twin's flags (``NAME=FLAGS``). The evals run in ``--jobs`` worker processes
(default: one per core), each calling the eval command's ``main`` in-process for eval after
eval, so the imports and JAX's compiles are paid once per worker, not once per eval (the
earlier one-subprocess-per-eval loop took ~45 s an eval on a loaded 2-core machine, most of it
start-up). ``--jobs 1`` runs every eval in this process. An eval's numbers do not depend on the
worker or the order: each is the same command with the same arguments
(``tests/test_twin_units.py`` checks them against ``python -m aero_jax.hardware eval`` run as
its own program). The default units are the identification's
twin (thrust x0.8, damping x1.5, centre of mass x1.3: ``results/reference/identification``) and
the same unit with a 1 V dead band. Writes ``STUDY/twin_units/`` (or ``--out``): ``table.md``,
``table.csv`` (per arm and unit: median, mean and worst deviation over the seeds, the seeds
under 4 deg, the median voltage), ``runs.json`` (every eval's metrics) and each eval's own
directory under ``evals/``. An eval that fails ends the command with its exit status.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import csv
import io
import json
import math
import multiprocessing
import os
import shlex
import sys
import tempfile
from pathlib import Path

import numpy as np

from aero_jax import stats
from aero_jax.learner.policy_files import read_policies_index
from aero_jax.store import file_names, files
from aero_jax.task.evaluation import THRESHOLD_DEG

IDENTIFIED_TWIN = "--mismatch thrust_scale=0.8 Dp=1.5 Dm=1.3"
DEFAULT_UNITS = (f"identified_twin={IDENTIFIED_TWIN}", f"identified_twin+1V_band={IDENTIFIED_TWIN} --plant @dz1")
"""``@dz1`` is a plant file with ``dead_zone = 1.0`` that the command writes itself."""


def _parse_unit(text: str, dz1: Path) -> tuple[str, list[str]]:
    name, sep, flags = text.partition("=")
    if not sep or not name.strip():
        raise ValueError(f"--unit {text!r}: expected NAME=FLAGS (flags of python -m aero_jax.hardware eval)")
    return name.strip(), [str(dz1) if f == "@dz1" else f for f in shlex.split(flags)]


def eval_argv(study: Path, arm: str, seed: int, flags: list[str], out: Path) -> list[str]:
    """The arguments of ``python -m aero_jax.hardware`` for one twin evaluation."""
    return [
        "eval",
        "--backend",
        "sim",
        "--no-realtime",
        "--policy",
        str(study),
        "--arm",
        arm,
        "--seed",
        str(seed),
        "--out",
        str(out),
        "--log-level",
        "WARNING",
        *flags,
    ]


def _run_eval(study: Path, arm: str, seed: int, flags: list[str], out: Path) -> dict:
    """One twin evaluation in this process; its ``eval_metrics.json`` (raises ``RuntimeError``,
    with the command, its exit status and its last line of error output, if it failed).

    The eval command's own ``main`` (its checks, its device, its scoring, its exit statuses), with
    two of its costs cut (:func:`_lean_options`): no ``eval_trace.png`` (the trace stays in
    ``eval_trace.npz``) and no ``transitions.csv`` (the per-period log), and its JAX-model
    reference run compiled once per process and arm instead of once per eval. The twin's
    numbers are untouched (``tests/test_twin_units.py`` checks them against the command). The
    ``model`` entry of ``eval_metrics.json`` (the JAX model's own score of the policy, a
    reference only: no table uses it) comes from the jitted program; for a smooth policy it
    equals the command's op-by-op one to about 1e-5 deg, for a bang-bang one (``baseline+norm``)
    float rounding grows over the 800 chattering steps and it can differ by tenths of a degree
    (measured: seed 1 on the identified twin, 4.66 against 5.25 deg)."""
    from aero_jax.hardware import cli  # imports JAX: only where an eval runs

    argv = eval_argv(study, arm, seed, flags, out)
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            code = cli.main(argv, eval_options=_lean_options(cli))
        except SystemExit as exit_:  # argparse refusing a flag of the unit
            code = exit_.code if isinstance(exit_.code, int) else 2
    (out / "transitions.csv").unlink(missing_ok=True)
    if code != 0:
        tail = (err.getvalue().strip().splitlines() or ["(no output)"])[-1]
        raise RuntimeError(f"python -m aero_jax.hardware {shlex.join(argv)}: exit {code}: {tail}")
    return json.loads((out / "eval_metrics.json").read_text())


_JITTED_MODEL = {}


def _lean_options(cli):
    """The eval command's :class:`~aero_jax.hardware.cli.EvalOptions` without the plot and with
    the JAX-model run jitted once per process. Measured on the loaded 2-core machine: of an eval's
    ~60 s, ~35 s were the model run's compile (the op-by-op ``evaluate_policy`` compiles its scan
    at every call) and ~12 s the PNG."""
    if "f" not in _JITTED_MODEL:
        import jax

        from aero_jax.learner import ppo

        _JITTED_MODEL["f"] = jax.jit(ppo.evaluate_policy)  # pure (evaluation.rollout): one compile per arm
    return cli.EvalOptions(plot=False, evaluate_model=_JITTED_MODEL["f"])


def _run_evals(jobs: list[tuple], workers: int, progress=None) -> list[dict]:
    """``_run_eval(*job)`` for every job, in ``workers`` processes (1: in this one); the metrics in
    the jobs' order. The first failure cancels the evals not yet started and is raised."""
    if workers <= 1:
        results = []
        for job in jobs:
            results.append(_run_eval(*job))
            if progress:
                progress(job, results[-1])
        return results
    # spawn, not fork: a forked child of a process that has started JAX's threads can hang.
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(_run_eval, *job): i for i, job in enumerate(jobs)}
        results: list = [None] * len(jobs)
        try:
            for fut in concurrent.futures.as_completed(futures):
                i = futures[fut]
                results[i] = fut.result()
                if progress:
                    progress(jobs[i], results[i])
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return results


def table(rows: dict, arms: list[str], units: list[str]) -> list[dict]:
    """Per arm and unit: the statistics over the seeds, with 95 % intervals (a bootstrap over the
    seeds for the mean, Wilson for the share under 4 deg) and, for every arm after the first, the
    test of its mean deviation against the first arm's on the same unit (Welch with 5 or more
    seeds a side, else an exact permutation test: :func:`aero_jax.stats.difference_p`)."""
    out = []
    for arm in arms:
        for unit in units:
            dev = np.asarray([r["deviation_deg"] for r in rows[arm][unit]])
            volt = np.asarray([r["voltage"] for r in rows[arm][unit]])
            k = int((dev < THRESHOLD_DEG).sum())
            lo, hi = stats.bootstrap_ci(dev)
            wlo, whi = stats.wilson(k, len(dev))
            ref = np.asarray([r["deviation_deg"] for r in rows[arms[0]][unit]])
            p, test = (math.nan, "") if arm == arms[0] else stats.difference_p(dev, ref)
            out.append(
                {
                    "arm": arm,
                    "unit": unit,
                    "seeds": len(dev),
                    "median deviation (deg)": float(np.median(dev)),
                    "mean deviation (deg)": float(dev.mean()),
                    "worst deviation (deg)": float(dev.max()),
                    "seeds < 4 deg": k,
                    "median voltage (V)": float(np.median(volt)),
                    "mean deviation 95% low (deg)": lo,
                    "mean deviation 95% high (deg)": hi,
                    "share < 4 deg Wilson 95% low": wlo,
                    "share < 4 deg Wilson 95% high": whi,
                    "mean voltage (V)": float(volt.mean()),
                    f"p deviation vs {arms[0]}": p,
                    "test": test,
                }
            )
    return out


def markdown(rows: list[dict]) -> str:
    lines = [
        "| arm | unit | median ° | mean ° [95 % CI] | worst ° | seeds < 4° [Wilson 95 %] | median V | "
        "p (mean °) vs first arm |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        p = next(v for key, v in r.items() if key.startswith("p deviation vs "))
        test = f"{stats.format_p(p)} ({r['test']}, n = {r['seeds']} + {r['seeds']})" if r["test"] else "reference"
        wlo, whi = 100 * r["share < 4 deg Wilson 95% low"], 100 * r["share < 4 deg Wilson 95% high"]
        lines.append(
            f"| {r['arm']} | {r['unit']} | {r['median deviation (deg)']:.2f} | "
            f"{r['mean deviation (deg)']:.2f} "
            f"[{r['mean deviation 95% low (deg)']:.2f}, {r['mean deviation 95% high (deg)']:.2f}] | "
            f"{r['worst deviation (deg)']:.2f} | {r['seeds < 4 deg']}/{r['seeds']} [{wlo:.0f}-{whi:.0f} %] | "
            f"{r['median voltage (V)']:.2f} | {test} |"
        )
    lines += [
        "",
        "Each row: the final policy of every seed (n = the seeds column) on the twin unit, the 80 s "
        "profile once per seed. Mean 95 % CI: percentile bootstrap over the seeds (10^4 resamples); seeds "
        "< 4°: the count, with its Wilson 95 % interval; p: two-sided test of the mean deviation against the "
        "first arm on the same unit (Welch's t with 5 or more seeds a side, else an exact permutation test).",
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.tools.twin_units", description=__doc__.split("\n")[0])
    p.add_argument("study", type=Path, help="a finished sweep's output directory")
    p.add_argument(
        "--unit",
        action="append",
        metavar="NAME=FLAGS",
        help="a unit: flags of python -m aero_jax.hardware eval (repeatable; default: the "
        "identification's twin, with and without a 1 V dead band)",
    )
    p.add_argument("--seeds", type=int, help="the first N seeds of every arm (default all)")
    p.add_argument("--arms", help="comma-separated subset of the study's arms")
    p.add_argument("--out", type=Path, help="output directory (default STUDY/twin_units)")
    p.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="worker processes (default: one per core; 1: every eval in this process)",
    )
    args = p.parse_args(argv)
    try:
        if args.jobs < 1:
            raise ValueError(f"--jobs {args.jobs}: give 1 or more worker processes")
        index = read_policies_index(args.study)
        arms = args.arms.split(",") if args.arms else list(index["arms"])
        unknown = [a for a in arms if a not in index["arms"]]
        if unknown:
            raise ValueError(f"--arms: unknown arm(s) {', '.join(unknown)}; valid arms: {', '.join(index['arms'])}")
        seeds = range(min(args.seeds or index["seeds"], index["seeds"]))
        out = args.out or args.study / "twin_units"
        dz1 = Path(tempfile.mkdtemp()) / "dead_zone_1V.toml"
        dz1.write_text("[plant]\ndead_zone = 1.0\n")
        units = [_parse_unit(u, dz1) for u in (args.unit or DEFAULT_UNITS)]
        labels = [(arm, name, s) for arm in arms for name, _ in units for s in seeds]
        flags_of = dict(units)
        jobs = [
            (args.study, arm, s, flags_of[name], out / "evals" / f"{_safe(arm)}_{name}_seed{s}")
            for arm, name, s in labels
        ]
        label_of = {job[4]: label for job, label in zip(jobs, labels)}
        done = [0]

        def progress(job, m):
            done[0] += 1
            arm, name, s = label_of[job[4]]
            print(
                f"[twin_units] {done[0]}/{len(jobs)} {arm} on {name}, seed {s}: {m['deviation_deg']:.2f} deg",
                file=sys.stderr,
                flush=True,
            )

        metrics = _run_evals(jobs, min(args.jobs, len(jobs)), progress)
        rows = {a: {name: [] for name, _ in units} for a in arms}
        for (arm, name, s), m in zip(labels, metrics):
            rows[arm][name].append(
                {"seed": s, "deviation_deg": m["deviation_deg"], "voltage": m["voltage"], "crashed": m["crashed"]}
            )
    except (ValueError, RuntimeError, FileNotFoundError) as err:
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2 if not isinstance(err, RuntimeError) else 1
    stats = table(rows, arms, [u for u, _ in units])
    files.atomic_write_text(out / "table.md", markdown(stats))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(stats[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(stats)
    files.atomic_write_text(out / "table.csv", buf.getvalue())
    declared = dict(t.split("=", 1) for t in (args.unit or DEFAULT_UNITS))
    files.atomic_write_json(out / "runs.json", {"units": declared, "runs": rows})
    print(markdown(stats), end="")
    return 0


def _safe(arm: str) -> str:
    return file_names.file_name(arm)  # the one rule an arm becomes a path by


if __name__ == "__main__":
    sys.exit(main())
