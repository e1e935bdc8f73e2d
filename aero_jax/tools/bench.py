"""``python -m aero_jax.bench``: throughput of the compiled study, measured, not guessed.

For each number of parallel runs (default 1, 10, 50, 150, 300, 600) and matmul precision (``--precision
f32,bf16``, :attr:`aero_jax.learner.ppo.PPOConfig.precision`) a fresh worker process compiles
the sweep's chunk program (``runner.make_chunk_fn``: rollouts, PPO updates and the in-graph
evaluations, exactly what ``python -m aero_jax.sweep`` runs), times it, and reports

* aggregate env-steps/s including updates and evaluations (timed over iterations 5..9, which
  hold one evaluation: the study's ratio of 1 evaluation per 4.9 iterations);
* compile time (the first call minus one timed chunk);
* peak resident memory of the worker;
* the projected wall time of the full study (150 runs x 489 iterations) as the sweep trains
  it by default (:func:`aero_jax.sweep.parallel.default_runs_at_once`: all 150 at once on a
  2-core host): compile + groups x 489 x the time per iteration of one group (and for all 150
  at once where that is not the default); with ``--study DIR`` also a finished sweep's measured time
  (its ``manifest.json``: wall time and every chunk's) beside this benchmark's projection of it.
  ``--grouping ROUNDS`` times the 150 runs in groups of 150, 75, 50, 30 and 25, interleaved.

``--vs-rejax`` times rejax's PPO (the vmapped-JAX peer, on :mod:`aero_jax.gymnax` with SB3's
shapes, one jitted ``vmap(train)`` over the runs at XLA's default CPU settings) at the same run
counts, ``--vs-sb3`` SB3 PPO at its defaults (through ``aero_jax.gym``, one process), each in
the same invocation, so that the ratios are side by side. ``--levers`` also times the 150-run
program under the XLA CPU settings this project chose between, splits an iteration into
rollout, update and evaluation (per precision), and times the code-level levers and the
update's dots on their own (:mod:`aero_jax.tools.bench_parts`).
Writes ``results/bench/bench.md``, ``bench.json`` and ``scaling.png``
(:mod:`aero_jax.tools.bench_render`, which also re-renders a saved ``bench.json``).

This module measures: the command line, the worker processes and what each times.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from aero_jax.store import provenance
from aero_jax.sweep import parallel  # no JAX import: the workers configure XLA's devices first

from aero_jax.tools.bench_levers import (  # noqa: F401 (the benchmark's public names)
    CHUNK, CORES, GROUPINGS, LEVERS, OUT, PRECISIONS, STUDY_ITERATIONS, STUDY_RUNS, Lever)


def _log(message: str) -> None:
    """Progress on stderr (stdout carries the report, and a worker's one JSON line)."""
    print(message, file=sys.stderr)


def worker(n_runs: int, devices: int, single_threaded_eigen: bool, per_device: bool = True,
           minibatch_unroll: int | None = None, precision: str = "f32") -> dict:
    """Time the chunk program for ``n_runs`` runs in this (fresh) process."""
    parallel.configure_host_devices(devices, single_threaded_eigen=single_threaded_eigen)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from aero_jax.task import env
    from aero_jax.learner import ppo
    from aero_jax.sweep import runner

    config = ppo.PPOConfig.from_defaults(precision=precision, **({} if minibatch_unroll is None else
                                                                 {"minibatch_unroll": minibatch_unroll}))
    mesh = parallel.run_mesh()
    n_padded = parallel.padded_size(n_runs, mesh)
    presets = ["baseline", "new_setting", "new_setting+action_penalty"]
    params = env.stack([env.make_params(presets[i % 3]) for i in range(n_padded)])
    keys = np.stack([np.asarray(jax.random.PRNGKey(i)) for i in range(n_padded)])
    env_p = parallel.shard_runs(params, mesh)
    ppo_runs = {}  # no per-run PPO fields: the program the ablation study compiles
    state = runner.make_init_fn(config, mesh)(env_p, parallel.shard_runs(keys, mesh), ppo_runs)
    chunk = runner.make_chunk_fn(config, CHUNK, mesh, per_device=per_device)

    t0 = time.perf_counter()
    state, m = chunk(env_p, state, jnp.int32(0), ppo_runs)
    jax.block_until_ready(m)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, m = chunk(env_p, state, jnp.int32(CHUNK), ppo_runs)
    jax.block_until_ready(m)
    timed = time.perf_counter() - t0
    if getattr(chunk, "_cache_size", lambda: 1)() > 1:  # a recompilation would be in the timed call
        raise RuntimeError("the chunk program recompiled on its second call")
    assert int(np.asarray(m.eval_step)[0].max()) > 0, "the timed chunk must hold an evaluation"
    per_iteration = timed / CHUNK
    return {
        "runs": n_runs, "precision": precision, "devices": len(jax.devices()),
        "device_kind": jax.devices()[0].device_kind, "single_threaded_eigen": single_threaded_eigen,
        "steps_per_s": n_runs * CHUNK * config.n_steps / timed,
        "s_per_iteration": per_iteration,
        "compile_s": max(first - timed, 0.0),
        "peak_rss_gib": provenance.peak_rss_gib(),
    }


def run_worker(n_runs: int, devices: int, single_threaded_eigen: bool, xla_flags: str = "",
               kind: str = "--worker", per_device: bool = True, minibatch_unroll: int | None = None,
               precision: str = "f32") -> dict:
    """One measurement in a fresh process (XLA reads its flags once per process)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if xla_flags:
        env["XLA_FLAGS"] = xla_flags
    cmd = [sys.executable, "-m", "aero_jax.bench", kind, str(n_runs), "--devices", str(devices),
           "--eigen", "single" if single_threaded_eigen else "multi"] + ([] if per_device else ["--partitioner"])
    if minibatch_unroll is not None:
        cmd += ["--minibatch-unroll", str(minibatch_unroll)]
    cmd += ["--precision", precision]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark worker failed: {' '.join(cmd)}\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def rejax_worker(n_runs: int) -> dict:
    """rejax's PPO with SB3's shapes on ``aero_jax.gymnax`` (the New setting), ``n_runs`` agents
    in one jitted ``vmap(train)``, at XLA's default CPU settings (what a rejax user runs):
    seconds per PPO iteration (2,048 steps, 10 epochs x 32 minibatches of 64, 64-64 tanh)."""
    import jax
    import jax.numpy as jnp
    import rejax

    from aero_jax import gymnax as aero_gymnax

    env, params = aero_gymnax.make("new_setting")
    steps = 2048
    algo = rejax.PPO.create(
        env=env, env_params=params, num_envs=1, num_steps=steps, num_epochs=10, num_minibatches=32,
        learning_rate=3e-4, gamma=0.99, gae_lambda=0.95, clip_eps=0.2, ent_coef=0.0, vf_coef=0.5,
        max_grad_norm=0.5, total_timesteps=CHUNK * steps, eval_freq=CHUNK * steps, skip_initial_evaluation=True,
        agent_kwargs={"activation": "tanh", "hidden_layer_sizes": (64, 64)})
    algo = algo.replace(eval_callback=lambda algo, ts, rng: jnp.zeros(()))  # training alone
    keys = jax.random.split(jax.random.PRNGKey(0), n_runs)
    t0 = time.perf_counter()
    train = jax.jit(jax.vmap(algo.train)).lower(keys).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(train(keys))
    t0 = time.perf_counter()
    ts, _ = train(keys)
    jax.block_until_ready(ts)
    timed = time.perf_counter() - t0
    if int(jax.device_get(ts.global_step)[0]) != CHUNK * steps:
        raise RuntimeError("rejax trained another number of steps than timed")
    return {"runs": n_runs, "s_per_iteration": timed / CHUNK, "steps_per_s": n_runs * CHUNK * steps / timed,
            "compile_s": compile_s, "devices": len(jax.devices())}


def run_rejax(n_runs: int) -> dict | None:
    """:func:`rejax_worker` in a fresh process with XLA's defaults; None without rejax."""
    try:
        import rejax  # noqa: F401
    except ImportError:
        return None
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    cmd = [sys.executable, "-m", "aero_jax.bench", "--rejax-worker", str(n_runs)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"rejax worker failed: {' '.join(cmd)}\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def sb3_steps_per_s(steps: int = 8192) -> float | None:
    """SB3 PPO (defaults, one env, CPU torch) on ``aero_jax.gym``; None if SB3 is missing."""
    try:
        import torch
        from stable_baselines3 import PPO

        from aero_jax import gym as aero_gym
    except ImportError:
        return None
    torch.set_num_threads(1)
    model = PPO("MlpPolicy", aero_gym.Aero2PitchEnv(preset="new_setting"), seed=0, device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t0)


def measure_grouping(rounds: int, single_threaded_eigen: bool, log=None) -> dict:
    """The study's 150 runs trained in groups of each of :data:`GROUPINGS`, measured in
    ``rounds`` interleaved rounds (one fresh worker per group size and round, so the VM's
    drift falls on every size alike): ``{runs at once: [s per iteration of all 150, ...]}``."""
    out = {g: [] for g in GROUPINGS}
    for _ in range(rounds):
        for g in GROUPINGS:
            r = run_worker(g, parallel.default_host_devices(g), single_threaded_eigen)
            out[g].append(STUDY_RUNS // g * r["s_per_iteration"])
            if log:
                log(f"grouping {g} x {STUDY_RUNS // g}: {out[g][-1]:.3f} s per iteration of {STUDY_RUNS} runs")
    return out


def measure_scaling(runs: list[int], precisions: list[str], devices: int | None,
                    single_threaded_eigen: bool) -> list[dict]:
    """One :func:`worker` row per precision and run count (``devices`` None: the sweep's)."""
    rows = []
    for prec in precisions:
        for n in runs:
            r = run_worker(n, devices or parallel.default_host_devices(n), single_threaded_eigen, precision=prec)
            rows.append(r)
            _log(f"{n:4d} runs, {prec}: {r['steps_per_s']:10,.0f} env-steps/s, {r['s_per_iteration']:.3f} s/iteration, "
                 f"compile {r['compile_s']:.1f} s, peak {r['peak_rss_gib']:.2f} GiB")
    return rows


def measure_rejax(runs: list[int]) -> dict:
    """``{run count: rejax's row}`` (empty without rejax)."""
    rejax = {}
    for n in runs:
        row = run_rejax(n)
        if row is None:
            _log("rejax is not installed (pip install -e '.[gymnax]'): no rejax rows")
            break
        rejax[n] = row
        _log(f"{n:4d} runs, rejax: {row['s_per_iteration']:.3f} s/iteration")
    return rejax


def measure_levers(rows: list[dict], study_devices: int, single_threaded_eigen: bool) -> dict:
    """``{lever id: row}`` for :data:`LEVERS` at 150 runs: a fresh worker each, except where the
    scaling series already measured that setting (``rows``' 150-run row of its precision)."""
    scaled = {p: next((r for r in rows if r["runs"] == STUDY_RUNS and r.get("precision") == p), None)
              for p in PRECISIONS}
    levers = {}
    for key, lv in LEVERS.items():
        same_setting = (not lv.xla_flags and lv.per_device and lv.minibatch_unroll is None
                        and lv.devices == study_devices and lv.single_threaded_eigen == single_threaded_eigen)
        measured = scaled["bf16"] if lv.precision == "bf16" else (scaled["f32"] if lv.precision is None else None)
        if same_setting and measured:
            levers[key] = measured  # the scaling series already measured this setting
        else:
            levers[key] = run_worker(STUDY_RUNS, lv.devices, lv.single_threaded_eigen, lv.xla_flags,
                                     per_device=lv.per_device, minibatch_unroll=lv.minibatch_unroll,
                                     precision=lv.precision or "f32")
        _log(f"{lv.description}: {levers[key]['s_per_iteration']:.3f} s/iteration")
    return levers


def measure_parts(precisions: list[str], study_devices: int, single_threaded_eigen: bool) -> tuple[dict, dict]:
    """``(components, kernels)``: an iteration split into its parts at 150 runs for f32 and each
    of ``precisions`` (:func:`bench_parts.component_times`), and :func:`bench_parts.kernel_times`
    on one device with its per-device share of the runs."""
    parts = {prec: run_worker(STUDY_RUNS, study_devices, single_threaded_eigen, kind="--parts-worker",
                              precision=prec) for prec in dict.fromkeys(["f32", *precisions])}
    kernels = run_worker(STUDY_RUNS // study_devices, 1, True, kind="--kernels-worker")
    _log(f"components: {parts}\nkernels: {kernels}")
    return parts, kernels


def measured_study(study_dir: Path) -> dict:
    """What a finished sweep's ``manifest.json`` says about its time: wall [s], compile and first
    chunk, the median chunk's time per iteration, precision and grouping."""
    from aero_jax.config import ConfigError
    from aero_jax.store.files import FileFormatError, read_json

    path = Path(study_dir) / "manifest.json"
    try:
        m = read_json(path, "a sweep's manifest")
    except FileFormatError as err:
        raise ConfigError(f"--study {study_dir}: cannot read {err}") from None
    chunks = sorted(m.get("chunk_wall_s") or [])
    if not chunks or "layout" not in m:
        raise ConfigError(f"--study {study_dir}: {path} has no chunk_wall_s/layout (a run before they were recorded)")
    per_chunk = m.get("chunk_iterations") or 10
    runs = len(m.get("arms", [])) * int(m.get("seeds", 0))
    precision = (m.get("overrides_for_every_arm") or {}).get("precision") or (m.get("ppo") or {}).get("precision", "f32")
    return {"dir": str(study_dir), "sweep": m.get("sweep"), "runs": runs, "wall_s": m["wall_s"],
            "compile_and_first_chunk_s": m.get("compile_and_first_chunk_s"), "precision": precision,
            "runs_at_once": m["layout"]["runs_at_once"], "devices": m["layout"]["devices"],
            "median_s_per_iteration": chunks[len(chunks) // 2] / per_chunk, "iterations": m.get("iterations")}


def measure(args: argparse.Namespace) -> dict:
    """Every measurement ``args`` ask for, in :func:`bench_render.write_report`'s keywords (a
    bad ``--study`` is refused, as a ``ConfigError``, before anything is measured)."""
    studies = [measured_study(d) for d in args.study]
    single = args.eigen == "single"
    rows = measure_scaling(args.runs, args.precision, args.devices, single)
    rejax = measure_rejax(args.runs) if args.vs_rejax else {}
    grouping = measure_grouping(args.grouping, single, _log) if args.grouping else None
    levers, parts, kernels = {}, None, None
    if args.levers:
        study_devices = args.devices or parallel.default_host_devices(STUDY_RUNS)
        levers = measure_levers(rows, study_devices, single)
        parts, kernels = measure_parts(args.precision, study_devices, single)
    sb3 = sb3_steps_per_s() if args.vs_sb3 else None
    return {"rows": rows, "levers": levers, "sb3": sb3, "parts": parts, "kernels": kernels, "rejax": rejax,
            "studies": studies, "grouping": grouping}


def worker_command(args: argparse.Namespace) -> int:
    """The hidden worker modes (``--worker``, ``--rejax-worker``, ``--parts-worker``,
    ``--kernels-worker``): one measurement in this process, printed as one JSON line."""
    precision = args.precision[0]
    if args.rejax_worker:
        result = rejax_worker(args.rejax_worker)
    elif args.worker:
        devices = args.devices or parallel.default_host_devices(args.worker)
        result = worker(args.worker, devices, args.eigen == "single", not args.partitioner,
                        args.minibatch_unroll, precision)
    else:
        from aero_jax.tools import bench_parts

        parallel.configure_host_devices(args.devices or parallel.default_host_devices(STUDY_RUNS),
                                        single_threaded_eigen=args.eigen == "single")
        result = (bench_parts.component_times(args.parts_worker, precision) if args.parts_worker
                  else bench_parts.kernel_times(args.kernels_worker))
    print(json.dumps(result))
    return 0


def _csv_list(text: str, cast, valid=None, what="value") -> list:
    items = [x.strip() for x in text.split(",") if x.strip()]
    try:
        values = [cast(x) for x in items]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated {what}s") from None
    if not values or (valid is not None and any(v not in valid for v in values)):
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated {what}s"
                                         + (f" from {', '.join(valid)}" if valid else ""))
    if cast is int and any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: run counts are positive")
    return values


def parse_args(argv=None) -> argparse.Namespace:
    """The command line (the suppressed options are the worker processes')."""
    p = argparse.ArgumentParser(prog="python -m aero_jax.bench", description=__doc__.split("\n")[0])
    p.add_argument("--runs", default=[1, 10, 50, 150, 300, 600], type=lambda t: _csv_list(t, int, what="run count"),
                   help="comma-separated parallel run counts (default 1,10,50,150,300,600: the study's 150 and "
                        "the larger batches of a search)")
    p.add_argument("--precision", default=["f32"], type=lambda t: _csv_list(t, str, PRECISIONS, "precision"),
                   help="comma-separated matmul precisions of the scaling series: f32, bf16 (PPOConfig.precision)")
    p.add_argument("--levers", action="store_true", help="also time the XLA CPU settings side by side")
    p.add_argument("--vs-sb3", action="store_true", help="also time SB3 PPO (needs stable-baselines3)")
    p.add_argument("--vs-rejax", action="store_true", help="also time rejax's PPO at the same run counts "
                                                            "(needs the gymnax extra)")
    p.add_argument("--grouping", type=int, default=0, metavar="ROUNDS",
                   help=f"also time the study's {STUDY_RUNS} runs in groups of {', '.join(map(str, GROUPINGS))} "
                        "over ROUNDS interleaved rounds (what --max-parallel's default rests on)")
    p.add_argument("--study", type=Path, metavar="DIR", action="append", default=[],
                   help="a finished sweep's output directory: its measured time beside the projection (repeatable)")
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--rerender", type=Path, metavar="BENCH.json",
                   help="write bench.md and scaling.png again from a bench.json (the report's code changed, "
                        "the measurements did not); into --out")
    p.add_argument("--devices", type=int, help=argparse.SUPPRESS)  # default: what the sweep would use
    p.add_argument("--eigen", choices=["single", "multi"], default="single", help=argparse.SUPPRESS)
    p.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    p.add_argument("--rejax-worker", type=int, help=argparse.SUPPRESS)
    p.add_argument("--partitioner", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--minibatch-unroll", type=int, help=argparse.SUPPRESS)
    p.add_argument("--parts-worker", type=int, help=argparse.SUPPRESS)
    p.add_argument("--kernels-worker", type=int, help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv=None) -> int:
    """Parse, measure, render (or re-render a saved ``bench.json``, or be one worker)."""
    args = parse_args(argv)
    from aero_jax.tools import bench_render  # here: matplotlib only when a report is written

    if args.rerender:
        return bench_render.rerender(args.rerender, args.out)
    if args.rejax_worker or args.worker or args.parts_worker or args.kernels_worker:
        return worker_command(args)
    from aero_jax.config import ConfigError

    try:
        measured = measure(args)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(bench_render.write_report(out=args.out, **measured))
    return 0


if __name__ == "__main__":
    sys.exit(main())
