"""``python -m aero_jax.bench``: throughput of the compiled study, measured, not guessed.

For each number of parallel runs (default 1, 10, 50, 150, 300, 600) and matmul precision (``--precision
f32,bf16``, :attr:`aero_jax.learner.ppo.PPOConfig.precision`) a worker process of its own compiles
the sweep's chunk program (``runner.make_chunk_fn``: rollouts, PPO updates and the in-graph
evaluations, exactly what ``python -m aero_jax.sweep`` runs) once, and every compared row is then
timed in ``--rounds`` interleaved rounds (default 3: A B C, A B C, ...; the workers of a round are
alive together within the memory rule, :func:`run_rounds`), so that the VM's drift falls on every
row alike. Each row reports the median of its rounds with a 95 % bootstrap interval, each ratio
(aero_jax against rejax, a lever against the first) the median of its paired rounds' ratios with
its interval, and a ratio whose interval holds 1 says that the two rows cannot be told apart
(:mod:`aero_jax.tools.bench_stats`). Per row:

* aggregate env-steps/s including updates and evaluations (``--iterations`` 5, the default,
  times iterations 5..9, which hold one evaluation: the study's ratio of 1 per 4.9 iterations);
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
counts, ``--vs-sb3`` SB3 PPO and ``--vs-sbx`` SBX PPO (SB3's API on JAX; one and two processes
side by side) at their defaults through ``aero_jax.gym``, one run per process, all in the same
rounds, so that the ratios are side by side. ``--levers`` also times the 150-run
program under the XLA CPU settings this project chose between (``--levers layout``: only the
layouts ``--layout auto`` chooses among), and (``all``) splits an iteration into
rollout, update and evaluation (per precision), and times the code-level levers and the
update's dots on their own (:mod:`aero_jax.tools.bench_parts`). The machine's load before and
after is part of the report (:func:`load`).
Writes ``results/bench/bench.md``, ``bench.json`` and ``scaling.png``
(:mod:`aero_jax.tools.bench_render`, which also re-renders a saved ``bench.json``).

This module measures: the command line, the worker processes and what each times.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from aero_jax.store import provenance
from aero_jax.sweep import parallel  # no JAX import: the workers configure XLA's devices first
from aero_jax.tools.bench_levers import (  # noqa: F401 (the benchmark's public names)
    CHUNK,
    CORES,
    GROUPINGS,
    LAYOUT_LEVERS,
    LEVERS,
    OUT,
    PRECISIONS,
    STUDY_ITERATIONS,
    STUDY_RUNS,
    Lever,
)


def _log(message: str) -> None:
    """Progress on stderr (stdout carries the report, and a worker's one JSON line)."""
    print(message, file=sys.stderr)


def worker(
    n_runs: int,
    devices: int,
    single_threaded_eigen: bool,
    per_device: bool = True,
    minibatch_unroll: int | None = None,
    precision: str = "f32",
    serve: bool = False,
    iterations: int = CHUNK,
) -> dict:
    """Time the chunk program for ``n_runs`` runs in this (fresh) process. With ``serve``, print
    the first row and then time one more chunk per ``go`` line on stdin (:func:`_serve`), so
    that one compilation serves every interleaved round. ``iterations`` per chunk: the default 5
    times iterations 5..9, which hold one evaluation (the study's ratio of 1 per 4.9
    iterations); fewer time iterations 10.. (no evaluation; rejax's rows have none either)."""
    parallel.configure_host_devices(devices, single_threaded_eigen=single_threaded_eigen)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from aero_jax.learner import ppo
    from aero_jax.sweep import runner
    from aero_jax.task import env

    config = ppo.PPOConfig.from_defaults(
        precision=precision, **({} if minibatch_unroll is None else {"minibatch_unroll": minibatch_unroll})
    )
    mesh = parallel.run_mesh()
    n_padded = parallel.padded_size(n_runs, mesh)
    presets = ["baseline", "new_setting", "new_setting+action_penalty"]
    params = env.stack([env.make_params(presets[i % 3]) for i in range(n_padded)])
    keys = np.stack([np.asarray(jax.random.PRNGKey(i)) for i in range(n_padded)])
    env_p = parallel.shard_runs(params, mesh)
    ppo_runs = {}  # no per-run PPO fields: the program the ablation study compiles
    state = runner.make_init_fn(config, mesh)(env_p, parallel.shard_runs(keys, mesh), ppo_runs)
    chunk = runner.make_chunk_fn(config, iterations, mesh, per_device=per_device)
    timed_from = CHUNK if iterations == CHUNK else 2 * CHUNK

    t0 = time.perf_counter()
    state, m = chunk(env_p, state, jnp.int32(0), ppo_runs)
    jax.block_until_ready(m)
    first = time.perf_counter() - t0

    def timed_chunk():
        nonlocal state
        t0 = time.perf_counter()
        state, m = chunk(env_p, state, jnp.int32(timed_from), ppo_runs)
        jax.block_until_ready(m)
        timed = time.perf_counter() - t0
        if getattr(chunk, "_cache_size", lambda: 1)() > 1:  # a recompilation would be in the timed call
            raise RuntimeError("the chunk program recompiled on its second call")
        if iterations == CHUNK:
            assert int(np.asarray(m.eval_step)[0].max()) > 0, "the timed chunk must hold an evaluation"
        return timed

    timed = timed_chunk()
    row = {
        "runs": n_runs,
        "precision": precision,
        "devices": len(jax.devices()),
        "device_kind": jax.devices()[0].device_kind,
        "single_threaded_eigen": single_threaded_eigen,
        "per_device": per_device,
        "steps_per_s": n_runs * iterations * config.n_steps / timed,
        "s_per_iteration": timed / iterations,
        "iterations": iterations,
        "compile_s": max(first - timed, 0.0),
        "peak_rss_gib": provenance.peak_rss_gib(),
    }
    if serve:
        _serve(row, lambda: {"s_per_iteration": timed_chunk() / iterations})
    return row


def run_worker(
    n_runs: int,
    devices: int,
    single_threaded_eigen: bool,
    xla_flags: str = "",
    kind: str = "--worker",
    per_device: bool = True,
    minibatch_unroll: int | None = None,
    precision: str = "f32",
) -> dict:
    """One measurement in a fresh process (XLA reads its flags once per process)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if xla_flags:
        env["XLA_FLAGS"] = xla_flags
    cmd = [
        sys.executable,
        "-m",
        "aero_jax.bench",
        kind,
        str(n_runs),
        "--devices",
        str(devices),
        "--eigen",
        "single" if single_threaded_eigen else "multi",
    ] + ([] if per_device else ["--partitioner"])
    if minibatch_unroll is not None:
        cmd += ["--minibatch-unroll", str(minibatch_unroll)]
    cmd += ["--precision", precision]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark worker failed: {' '.join(cmd)}\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _serve(first: dict, again) -> None:
    """The served worker's protocol: print ``first`` (one JSON line), then for each ``go`` on
    stdin one JSON line of ``again()``; anything else (or the end of stdin) ends it."""
    print(json.dumps(first), flush=True)
    for line in sys.stdin:
        if line.strip() != "go":
            return
        print(json.dumps(again()), flush=True)


def rejax_worker(n_runs: int, serve: bool = False, iterations: int = CHUNK) -> dict:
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
        env=env,
        env_params=params,
        num_envs=1,
        num_steps=steps,
        num_epochs=10,
        num_minibatches=32,
        learning_rate=3e-4,
        gamma=0.99,
        gae_lambda=0.95,
        clip_eps=0.2,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        total_timesteps=iterations * steps,
        eval_freq=iterations * steps,
        skip_initial_evaluation=True,
        agent_kwargs={"activation": "tanh", "hidden_layer_sizes": (64, 64)},
    )
    algo = algo.replace(eval_callback=lambda algo, ts, rng: jnp.zeros(()))  # training alone
    keys = jax.random.split(jax.random.PRNGKey(0), n_runs)
    t0 = time.perf_counter()
    train = jax.jit(jax.vmap(algo.train)).lower(keys).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(train(keys))

    def timed_train():
        t0 = time.perf_counter()
        ts, _ = train(keys)
        jax.block_until_ready(ts)
        timed = time.perf_counter() - t0
        if int(jax.device_get(ts.global_step)[0]) != iterations * steps:
            raise RuntimeError("rejax trained another number of steps than timed")
        return timed

    timed = timed_train()
    row = {
        "runs": n_runs,
        "s_per_iteration": timed / iterations,
        "steps_per_s": n_runs * iterations * steps / timed,
        "compile_s": compile_s,
        "devices": len(jax.devices()),
        "iterations": iterations,
    }
    if serve:
        _serve(row, lambda: {"s_per_iteration": timed_train() / iterations})
    return row


PEER_STEPS = 4096
"""Env steps each SB3 / SBX round learns (two rollouts of 2,048 and their updates)."""


def _peer_worker(library: str, steps: int = PEER_STEPS, serve: bool = False) -> dict:
    """SB3 (torch, 1 thread) or SBX (JAX) PPO at its defaults (SB3's: 2,048-step rollouts, 10
    epochs x 32 minibatches of 64, 64-64 tanh) on ``aero_jax.gym`` (the New setting), one run in
    this process: env-steps/s of ``model.learn(steps)`` after one warm-up rollout and update
    (which holds SBX's compilation)."""
    from aero_jax import gym as aero_gym

    if library == "sb3":
        import torch
        from stable_baselines3 import PPO

        torch.set_num_threads(1)
    else:
        from sbx import PPO
    model = PPO("MlpPolicy", aero_gym.Aero2PitchEnv(preset="new_setting"), seed=0, device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=model.n_steps)
    warm_s = time.perf_counter() - t0

    def timed_learn():
        t0 = time.perf_counter()
        model.learn(total_timesteps=steps, reset_num_timesteps=False)
        return steps / (time.perf_counter() - t0)

    row = {
        "library": library,
        "steps_per_s": timed_learn(),
        "warm_up_s": warm_s,
        "n_steps": model.n_steps,
        "batch_size": model.batch_size,
        "n_epochs": model.n_epochs,
    }
    if serve:
        _serve(row, lambda: {"steps_per_s": timed_learn()})
    return row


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


@dataclasses.dataclass(frozen=True)
class Job:
    """One compared row: a served worker (``python -m aero_jax.bench`` ARGS ``--serve``) that
    compiles once and is timed once per round; ``copies`` processes started and timed together
    (SBX with two processes); ``value`` is the key of the per-round figure (``s_per_iteration``
    or ``steps_per_s``)."""

    name: str
    args: tuple
    memory_bytes: int
    xla_flags: str = ""
    copies: int = 1
    value: str = "s_per_iteration"


def _available_bytes() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` [bytes] (the machine is shared), None elsewhere."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def memory_batches(jobs: list[Job], budget: int | None) -> list[list[Job]]:
    """``jobs`` in order, cut into consecutive batches whose workers fit in ``budget`` bytes
    together (a job larger than the budget alone); None: one batch."""
    if budget is None:
        return [list(jobs)] if jobs else []
    batches, used = [], budget + 1
    for job in jobs:
        need = job.memory_bytes * job.copies
        if used + need > budget:
            batches.append([])
            used = 0
        batches[-1].append(job)
        used += need
    return batches


class _Served:
    """A :class:`Job`'s worker process(es), compiled and warm, timed on request."""

    def __init__(self, job: Job):
        self.job = job
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        if job.xla_flags:
            env["XLA_FLAGS"] = job.xla_flags
        cmd = [sys.executable, "-m", "aero_jax.bench", *job.args, "--serve"]
        self.procs = [
            subprocess.Popen(
                cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
            for _ in range(job.copies)
        ]

    def _read(self, proc) -> dict:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(
                f"benchmark worker {self.job.name!r} failed: {' '.join(self.job.args)}\n{proc.stderr.read()[-3000:]}"
            )
        return json.loads(line)

    def first(self) -> list[dict]:
        return [self._read(p) for p in self.procs]

    def go(self) -> list[dict]:
        for p in self.procs:  # every copy starts before any is read: they run side by side
            p.stdin.write("go\n")
            p.stdin.flush()
        return [self._read(p) for p in self.procs]

    def close(self) -> None:
        for p in self.procs:
            try:
                p.stdin.close()
                p.wait(timeout=60)
            except (OSError, subprocess.TimeoutExpired):
                p.kill()
                p.wait()


def run_rounds(jobs: list[Job], rounds: int, log=_log) -> dict:
    """Every job timed in ``rounds`` interleaved rounds (A B C, A B C, ...): ``{name: {"first":
    [each copy's first row], "rounds": [per round: the value, summed over copies for
    steps_per_s, the slowest copy's for s_per_iteration], "batch": index}}``. The workers of a
    batch (:func:`memory_batches`, within the memory rule's share of what is free) are alive
    together; each starts after the one before it is compiled and warm, so that compilations
    do not overlap (the compile times are the rows')."""
    from aero_jax.sweep import parallel as par

    memory = par.machine_memory_bytes()
    free = _available_bytes()
    budget = None if memory is None else int(min(par.MEMORY_SHARE * memory, 0.8 * free if free else memory))
    out = {}
    for b, batch in enumerate(memory_batches(jobs, budget)):
        served = []
        try:
            for job in batch:
                served.append(_Served(job))
                out[job.name] = {"first": served[-1].first(), "rounds": [], "batch": b}
                log(f"{job.name}: compiled and warm")
            for r in range(rounds):
                for w in served:
                    vals = [row[w.job.value] for row in w.go()]
                    v = sum(vals) if w.job.value == "steps_per_s" else max(vals)
                    out[w.job.name]["rounds"].append(v)
                    log(f"round {r + 1}/{rounds} {w.job.name}: {w.job.value} {v:.4g}")
        finally:
            for w in served:
                w.close()
    return out


def _aero_job(
    name: str,
    n_runs: int,
    devices: int,
    single: bool,
    precision: str = "f32",
    per_device: bool = True,
    minibatch_unroll: int | None = None,
    xla_flags: str = "",
    iterations: int = CHUNK,
) -> Job:
    from aero_jax.sweep import parallel as par

    args = [
        "--worker",
        str(n_runs),
        "--devices",
        str(devices),
        "--eigen",
        "single" if single else "multi",
        "--precision",
        precision,
        "--iterations",
        str(iterations),
    ] + ([] if per_device else ["--partitioner"])
    if minibatch_unroll is not None:
        args += ["--minibatch-unroll", str(minibatch_unroll)]
    return Job(name, tuple(args), par.BASE_BYTES + n_runs * par.RUN_BYTES, xla_flags)


def _row(result: dict) -> dict:
    """A job's report row: its first row with the median of its rounds, the rounds and their
    95 % interval (:mod:`aero_jax.tools.bench_stats`)."""
    from aero_jax.tools.bench_stats import summary

    row = dict(result["first"][0])
    key = "s_per_iteration" if "s_per_iteration" in row else "steps_per_s"
    st = summary(result["rounds"])
    row.update(
        {key: st["median"], "rounds": result["rounds"], "interval": [st["low"], st["high"]], "batch": result["batch"]}
    )
    if key == "s_per_iteration" and "runs" in row:
        row["steps_per_s"] = row["runs"] * 2048 / st["median"]
    return row


def _installed(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def plan_jobs(args: argparse.Namespace) -> tuple[list[Job], dict]:
    """The jobs of one invocation, in the order of a round (each run count's aero_jax rows next
    to rejax's, then the levers, then the one-run peers), and ``{lever id: job name}``."""
    single = args.eigen == "single"
    jobs = []
    rejax = args.vs_rejax and _installed("rejax")
    if args.vs_rejax and not rejax:
        _log("rejax is not installed (pip install -e '.[gymnax]'): no rejax rows")
    for n in args.runs:
        for prec in args.precision:
            jobs.append(
                _aero_job(
                    f"aero_jax {n} {prec}",
                    n,
                    args.devices or parallel.default_host_devices(n),
                    single,
                    prec,
                    iterations=args.iterations,
                )
            )
        if rejax:
            jobs.append(
                Job(
                    f"rejax {n}",
                    ("--rejax-worker", str(n), "--iterations", str(args.iterations)),
                    jobs[-1].memory_bytes,
                )
            )
    levers = {}
    if args.levers:
        study_devices = args.devices or parallel.default_host_devices(STUDY_RUNS)
        for key, lv in LEVERS.items():
            if not _wanted_lever(args.levers, key):
                continue
            same_setting = (
                not lv.xla_flags
                and lv.per_device
                and lv.minibatch_unroll is None
                and lv.devices == study_devices
                and lv.single_threaded_eigen == single
            )
            scaled = f"aero_jax {STUDY_RUNS} {lv.precision or 'f32'}"
            if same_setting and any(j.name == scaled for j in jobs):
                levers[key] = scaled  # the scaling series measures this setting already
                continue
            levers[key] = f"lever {key}"
            jobs.append(
                _aero_job(
                    levers[key],
                    STUDY_RUNS,
                    lv.devices,
                    lv.single_threaded_eigen,
                    lv.precision or "f32",
                    lv.per_device,
                    lv.minibatch_unroll,
                    lv.xla_flags,
                    args.iterations,
                )
            )
    peer_bytes = 2**30
    for flag, module, lib in ((args.vs_sb3, "stable_baselines3", "sb3"), (args.vs_sbx, "sbx", "sbx")):
        if not flag:
            continue
        if not _installed(module):
            _log(f"{module} is not installed (pip install -e '.[{lib}]'): no {lib} rows")
            continue
        jobs.append(Job(lib, ("--peer-worker", lib), peer_bytes, value="steps_per_s"))
        if lib == "sbx":
            jobs.append(Job("sbx x2", ("--peer-worker", lib), peer_bytes, copies=2, value="steps_per_s"))
    return jobs, levers


def _measure_levers_parts(args, single: bool):
    """:func:`_measure_parts` where ``--levers`` asks for it."""
    if args.levers != "all":
        return None, None
    return _measure_parts(args.precision, args.devices or parallel.default_host_devices(STUDY_RUNS), single)


def _measure_parts(precisions: list[str], study_devices: int, single_threaded_eigen: bool) -> tuple[dict, dict]:
    """``(components, kernels)``: an iteration split into its parts at 150 runs for f32 and each
    of ``precisions`` (:func:`bench_parts.component_times`), and :func:`bench_parts.kernel_times`
    on one device with its per-device share of the runs."""
    parts = {
        prec: run_worker(STUDY_RUNS, study_devices, single_threaded_eigen, kind="--parts-worker", precision=prec)
        for prec in dict.fromkeys(["f32", *precisions])
    }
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
    precision = (m.get("overrides_for_every_arm") or {}).get("precision") or (m.get("ppo") or {}).get(
        "precision", "f32"
    )
    return {
        "dir": str(study_dir),
        "sweep": m.get("sweep"),
        "runs": runs,
        "wall_s": m["wall_s"],
        "compile_and_first_chunk_s": m.get("compile_and_first_chunk_s"),
        "precision": precision,
        "runs_at_once": m["layout"]["runs_at_once"],
        "devices": m["layout"]["devices"],
        "median_s_per_iteration": chunks[len(chunks) // 2] / per_chunk,
        "iterations": m.get("iterations"),
    }


def load() -> dict:
    """The machine's load as the benchmark saw it: the 1/5/15-minute load averages, the core
    count, and ``top``'s first lines where it runs (the machine is shared: every figure is an
    upper bound of what this code costs)."""
    out = {
        "loadavg": list(os.getloadavg()),
        "cores": CORES,
        "when": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
    }
    try:
        top = subprocess.run(["top", "-b", "-n", "1"], capture_output=True, text=True, timeout=10).stdout
        out["top"] = top.splitlines()[:12]
    except (OSError, subprocess.TimeoutExpired):
        pass
    return out


def measure(args: argparse.Namespace) -> dict:
    """Every measurement ``args`` ask for, in :func:`bench_render.write_report`'s keywords (a
    bad ``--study`` is refused, as a ``ConfigError``, before anything is measured)."""
    studies = [measured_study(d) for d in args.study]
    single = args.eigen == "single"
    load_before = load()
    jobs, lever_jobs = plan_jobs(args)
    results = run_rounds(jobs, args.rounds)
    rows = [_row(results[f"aero_jax {n} {p}"]) for p in args.precision for n in args.runs]
    rejax = {n: _row(results[f"rejax {n}"]) for n in args.runs if f"rejax {n}" in results}
    levers = {key: _row(results[name]) for key, name in lever_jobs.items()}
    peers = {name: _row(results[name]) for name in ("sb3", "sbx", "sbx x2") if name in results}
    grouping = measure_grouping(args.grouping, single, _log) if args.grouping else None
    parts, kernels = _measure_levers_parts(args, single)
    sb3 = peers["sb3"]["steps_per_s"] if "sb3" in peers else None
    return {
        "rows": rows,
        "levers": levers,
        "sb3": sb3,
        "parts": parts,
        "kernels": kernels,
        "rejax": rejax,
        "studies": studies,
        "grouping": grouping,
        "peers": peers,
        "load": {"before": load_before, "after": load()},
    }


def _worker_command(args: argparse.Namespace) -> int:
    """The hidden worker modes (``--worker``, ``--rejax-worker``, ``--parts-worker``,
    ``--kernels-worker``): one measurement in this process, printed as one JSON line."""
    precision = args.precision[0]
    if args.rejax_worker:
        result = rejax_worker(args.rejax_worker, args.serve, args.iterations)
    elif args.peer_worker:
        result = _peer_worker(args.peer_worker, serve=args.serve)
    elif args.worker:
        devices = args.devices or parallel.default_host_devices(args.worker)
        result = worker(
            args.worker,
            devices,
            args.eigen == "single",
            not args.partitioner,
            args.minibatch_unroll,
            precision,
            args.serve,
            args.iterations,
        )
    else:
        from aero_jax.tools import bench_parts

        parallel.configure_host_devices(
            args.devices or parallel.default_host_devices(STUDY_RUNS), single_threaded_eigen=args.eigen == "single"
        )
        if args.parts_worker:
            result = bench_parts.component_times(args.parts_worker, precision)
        else:
            result = {
                **bench_parts.kernel_times(args.kernels_worker),
                "update_ops": bench_parts.update_op_profile(args.kernels_worker),
            }
    if not args.serve:  # a served worker printed its rows already
        print(json.dumps(result))
    return 0


def _csv_list(text: str, cast, valid=None, what="value") -> list:
    items = [x.strip() for x in text.split(",") if x.strip()]
    try:
        values = [cast(x) for x in items]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated {what}s") from None
    if not values or (valid is not None and any(v not in valid for v in values)):
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected comma-separated {what}s" + (f" from {', '.join(valid)}" if valid else "")
        )
    if cast is int and any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: run counts are positive")
    return values


def _lever_choice(text: str) -> str:
    """``all``, ``layout`` or comma-separated lever ids (:data:`LEVERS`)."""
    if text in ("all", "layout"):
        return text
    _csv_list(text, str, list(LEVERS), "lever id")
    return text


def _wanted_lever(choice: str, key: str) -> bool:
    return choice == "all" or (key in LAYOUT_LEVERS if choice == "layout" else key in choice.split(","))


def parse_args(argv=None) -> argparse.Namespace:
    """The command line (the suppressed options are the worker processes')."""
    p = argparse.ArgumentParser(prog="python -m aero_jax.bench", description=__doc__.split("\n")[0])
    p.add_argument(
        "--runs",
        default=[1, 10, 50, 150, 300, 600],
        type=lambda t: _csv_list(t, int, what="run count"),
        help="comma-separated parallel run counts (default 1,10,50,150,300,600: the study's 150 and "
        "the larger batches of a search)",
    )
    p.add_argument(
        "--precision",
        default=["f32"],
        type=lambda t: _csv_list(t, str, PRECISIONS, "precision"),
        help="comma-separated matmul precisions of the scaling series: f32, bf16 (PPOConfig.precision)",
    )
    p.add_argument(
        "--levers",
        nargs="?",
        const="all",
        type=_lever_choice,
        help="also time the XLA CPU settings side by side at 150 runs, and split an iteration into its "
        "parts; --levers layout: only the layouts --layout auto chooses among, no parts; "
        f"--levers ID,ID,...: those of {', '.join(LEVERS)}, no parts",
    )
    p.add_argument(
        "--iterations",
        type=lambda t: _csv_list(t, int, what="iteration count")[0],
        default=CHUNK,
        help=f"PPO iterations per timed chunk (default {CHUNK}: iterations 5..9, one evaluation; fewer: "
        "shorter rounds, without the evaluation)",
    )
    p.add_argument("--vs-sb3", action="store_true", help="also time SB3 PPO (needs stable-baselines3)")
    p.add_argument(
        "--vs-sbx",
        action="store_true",
        help="also time SBX PPO (SB3's API on JAX; the sbx extra), one and two processes",
    )
    p.add_argument(
        "--rounds",
        type=lambda t: _csv_list(t, int, what="round count")[0],
        default=3,
        help="interleaved rounds of every compared row (default 3): medians and 95%% intervals",
    )
    p.add_argument(
        "--vs-rejax", action="store_true", help="also time rejax's PPO at the same run counts (needs the gymnax extra)"
    )
    p.add_argument(
        "--grouping",
        type=int,
        default=0,
        metavar="ROUNDS",
        help=f"also time the study's {STUDY_RUNS} runs in groups of {', '.join(map(str, GROUPINGS))} "
        "over ROUNDS interleaved rounds (what --max-parallel's default rests on)",
    )
    p.add_argument(
        "--study",
        type=Path,
        metavar="DIR",
        action="append",
        default=[],
        help="a finished sweep's output directory: its measured time beside the projection (repeatable)",
    )
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument(
        "--rerender",
        type=Path,
        metavar="BENCH.json",
        help="write bench.md and scaling.png again from a bench.json (the report's code changed, "
        "the measurements did not); into --out",
    )
    p.add_argument("--devices", type=int, help=argparse.SUPPRESS)  # default: what the sweep would use
    p.add_argument("--eigen", choices=["single", "multi"], default="single", help=argparse.SUPPRESS)
    p.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    p.add_argument("--rejax-worker", type=int, help=argparse.SUPPRESS)
    p.add_argument("--partitioner", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--minibatch-unroll", type=int, help=argparse.SUPPRESS)
    p.add_argument("--parts-worker", type=int, help=argparse.SUPPRESS)
    p.add_argument("--peer-worker", choices=["sb3", "sbx"], help=argparse.SUPPRESS)
    p.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--kernels-worker", type=int, help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv=None) -> int:
    """Parse, measure, render (or re-render a saved ``bench.json``, or be one worker)."""
    args = parse_args(argv)
    from aero_jax.tools import bench_render  # here: matplotlib only when a report is written

    if args.rerender:
        return bench_render.rerender(args.rerender, args.out)
    if args.rejax_worker or args.worker or args.parts_worker or args.kernels_worker or args.peer_worker:
        return _worker_command(args)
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
