"""``python -m aero_jax.bench``: throughput of the compiled study, measured, not guessed.

For each number of parallel runs (default 1, 10, 50, 150) and matmul precision (``--precision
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
Writes ``results/bench/bench.md``, ``bench.json`` and ``scaling.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from aero_jax.sweep import parallel  # no JAX import: the workers configure XLA's devices first

CHUNK = 5
STUDY_RUNS, STUDY_ITERATIONS = 150, 489
PRECISIONS = ("f32", "bf16")
OUT = Path("results") / "bench"  # under the current directory, like the sweep's outputs

CORES = os.cpu_count() or 1
LEVERS = {
    "1 device, multi-threaded Eigen (XLA's default)": {"devices": 1, "single_threaded_eigen": False},
    "1 device, single-threaded Eigen": {"devices": 1, "single_threaded_eigen": True},
    "one host device per core, single-threaded Eigen": {"devices": CORES, "single_threaded_eigen": True},
    "two host devices per core, single-threaded Eigen, XLA's partitioner splits the program": {
        "devices": 2 * CORES, "single_threaded_eigen": True, "per_device": False},
    "two host devices per core, single-threaded Eigen, per-device program": {
        "devices": 2 * CORES, "single_threaded_eigen": True},
    "three host devices per core, single-threaded Eigen, per-device program (aero_jax's default for 150 at once)": {
        "devices": 3 * CORES, "single_threaded_eigen": True},
    "four host devices per core, single-threaded Eigen, per-device program": {
        "devices": 4 * CORES, "single_threaded_eigen": True},
    "three host devices per core, the minibatch loop unrolled x2 (`PPOConfig.minibatch_unroll`)": {
        "devices": 3 * CORES, "single_threaded_eigen": True, "minibatch_unroll": 2},
    "three host devices per core, bf16 hidden-layer matmuls (`PPOConfig.precision`)": {
        "devices": 3 * CORES, "single_threaded_eigen": True, "precision": "bf16"},
    "one host device per core, YNNPACK off (Eigen dots)": {
        "devices": CORES, "single_threaded_eigen": True, "xla_flags": "--xla_cpu_experimental_ynn_fusion_type="},
}
"""XLA CPU settings compared at 150 runs."""


def worker(n_runs: int, devices: int, single_threaded_eigen: bool, per_device: bool = True,
           minibatch_unroll: int | None = None, precision: str = "f32") -> dict:
    """Time the chunk program for ``n_runs`` runs in this (fresh) process."""
    parallel.configure_host_devices(devices, single_threaded_eigen=single_threaded_eigen)
    import resource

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
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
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


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}"


GROUPINGS = (150, 75, 50, 30, 25)
"""Runs at once compared for the study's 150 runs by ``--grouping`` (each divides 150)."""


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


def _grouping_lines(grouping: dict | None) -> list[str]:
    if not grouping:
        return []
    import statistics

    med = {int(g): statistics.median(v) for g, v in grouping.items()}
    default = parallel.default_runs_at_once(STUDY_RUNS)
    base = med.get(STUDY_RUNS)
    rounds = len(next(iter(grouping.values())))
    lines = ["", f"## Grouping the study's {STUDY_RUNS} runs (f32, {rounds} interleaved rounds)", "",
             f"| runs at once | host devices | s per iteration of all {STUDY_RUNS} (each round) | median | "
             "speed vs all at once |", "|---|---|---|---|---|"]
    for g, values in grouping.items():
        g = int(g)
        mark = " (default here)" if g == default else ""
        lines.append(f"| {g} x {STUDY_RUNS // g}{mark} | {parallel.default_host_devices(g)} | "
                     + ", ".join(f"{v:.3f}" for v in values)
                     + f" | {med[g]:.3f} | " + (f"{base / med[g]:.2f}x" if base else "-") + " |")
    return lines


def project_study(rows: list[dict], precision: str, runs_at_once: int) -> dict | None:
    """The full study's projected wall time [s] at ``precision`` when trained ``runs_at_once``
    runs at a time, from the scaling row of that many runs: compile + groups x 489 x its time
    per iteration (None without that row)."""
    row = next((r for r in rows if r["runs"] == runs_at_once and r.get("precision", "f32") == precision), None)
    if row is None:
        return None
    groups = -(-STUDY_RUNS // runs_at_once)
    return {"precision": precision, "runs_at_once": runs_at_once, "groups": groups,
            "s_per_iteration": row["s_per_iteration"], "compile_s": row["compile_s"],
            "projected_s": row["compile_s"] + groups * STUDY_ITERATIONS * row["s_per_iteration"]}


def measured_study(study_dir: Path) -> dict:
    """What a finished sweep's ``manifest.json`` says about its time: wall [s], compile and first
    chunk, the median chunk's time per iteration, precision and grouping."""
    from aero_jax.config import ConfigError

    path = Path(study_dir) / "manifest.json"
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"--study {study_dir}: cannot read {path} ({err})") from None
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


def write_report(rows: list[dict], levers: dict, sb3: float | None, out: Path, parts: dict | None = None,
                 kernels: dict | None = None, rejax: dict | None = None, studies: list[dict] | None = None,
                 grouping: dict | None = None, command: list[str] | None = None) -> str:
    """``bench.md``, ``bench.json`` and ``scaling.png`` in ``out``; returns the markdown.
    ``parts`` maps a precision to :func:`bench_parts.component_times`, ``rejax`` a run count
    to :func:`rejax_worker`'s row, ``studies`` are :func:`measured_study`'s dicts, ``grouping``
    is :func:`measure_grouping`'s; ``command`` the benchmark's arguments (default: this
    process's)."""
    from aero_jax.store.files import atomic_write_text

    out.mkdir(parents=True, exist_ok=True)
    rejax = {int(n): r for n, r in (rejax or {}).items()}  # JSON keys are strings
    grouping = {int(g): v for g, v in grouping.items()} if grouping else None
    command = sys.argv[1:] if command is None else command
    precisions = list(dict.fromkeys(r.get("precision", "f32") for r in rows))
    kinds = sorted({r["device_kind"] for r in rows if "device_kind" in r}) or ["unknown"]
    lines = ["# aero_jax benchmark", "", f"Machine: {machine()}; XLA devices: {', '.join(kinds)}.",
             f"Command: `python -m aero_jax.bench {' '.join(command)}`; every row is one fresh process, "
             "all measured in this one run.", "",
             "| parallel runs | precision | XLA devices | env-steps/s (aggregate, with updates and evaluations) | "
             "s per PPO iteration | compile [s] | peak RSS [GiB] |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['runs']} | {r.get('precision', 'f32')} | {r.get('devices', '?')} | {r['steps_per_s']:,.0f} | "
                     f"{r['s_per_iteration']:.3f} | {r['compile_s']:.1f} | {r['peak_rss_gib']:.2f} |")
    lines += _peer_lines(rows, rejax, sb3)
    default_group = parallel.default_runs_at_once(STUDY_RUNS)
    projections = []
    for prec in precisions:
        for at_once in dict.fromkeys([default_group, STUDY_RUNS]):
            proj = project_study(rows, prec, at_once)
            if proj:
                projections.append(proj)
    if projections:
        lines += ["", f"## The full study ({STUDY_RUNS} runs x {STUDY_ITERATIONS} iterations)", "",
                  "| precision | runs at once | projected [min] | from |", "|---|---|---|---|"]
        for pr in projections:
            default = " (the sweep's default here)" if pr["runs_at_once"] == default_group else ""
            lines.append(f"| {pr['precision']} | {pr['runs_at_once']} x {pr['groups']}{default} | "
                         f"**{pr['projected_s'] / 60:.1f}** | {pr['compile_s']:.0f} s compile + {pr['groups']} x "
                         f"{STUDY_ITERATIONS} x {pr['s_per_iteration']:.3f} s |")
    one = next((r for r in rows if r["runs"] == 1 and r.get("precision", "f32") == "f32"), None)
    full = next((r for r in rows if r["runs"] == STUDY_RUNS and r.get("precision", "f32") == "f32"), None)
    if one and full:
        lines += ["", f"{STUDY_RUNS} runs in one program against 1 run: "
                      f"{full['steps_per_s'] / one['steps_per_s']:.1f}x the aggregate throughput."]
    for st in studies or []:
        row = next((r for r in rows if r["runs"] == st["runs_at_once"] and r.get("precision", "f32") == st["precision"]), None)
        text = (f"Measured: `{st['dir']}` ({st['sweep']}, {st['runs']} runs x {st['iterations']} iterations, "
                f"{st['precision']}, {st['runs_at_once']} at once on {st['devices']} devices): "
                f"**{st['wall_s'] / 60:.1f} min**, the median chunk {st['median_s_per_iteration']:.3f} s per iteration")
        if row:
            groups = -(-st["runs"] // st["runs_at_once"])
            proj = row["compile_s"] + groups * st["iterations"] * row["s_per_iteration"]
            text += (f"; this benchmark projects {proj / 60:.1f} min ({groups} x {st['iterations']} x "
                     f"{row['s_per_iteration']:.3f} s + compile; the sweep also checkpoints every chunk)")
        lines += ["", text + "."]
    lines += _grouping_lines(grouping)
    if levers:
        base = levers[next(iter(levers))]["s_per_iteration"]
        lines += ["", f"## XLA CPU levers, {STUDY_RUNS} runs, side by side", "",
                  "| setting | s per iteration | speed-up vs the first row |", "|---|---|---|"]
        for name, r in levers.items():
            lines.append(f"| {name} | {r['s_per_iteration']:.3f} | {base / r['s_per_iteration']:.2f}x |")
    lines += _parts_lines(parts, kernels)
    text = "\n".join(lines) + "\n"
    atomic_write_text(out / "bench.md", text)
    # Not key-sorted: the order of the levers, groupings and kernels is the report's order.
    atomic_write_text(out / "bench.json", json.dumps({"machine": machine(), "command": command, "rows": rows,
                                           "rejax": rejax, "sb3_steps_per_s": sb3, "projections": projections,
                                           "studies": studies, "grouping": grouping, "levers": levers, "components": parts,
                                           "kernels": kernels}, indent=2, default=str) + "\n")
    _plot(rows, rejax, sb3, out / "scaling.png")
    return text


def _peer_lines(rows: list[dict], rejax: dict, sb3: float | None) -> list[str]:
    """aero_jax (f32, the study's numbers) beside rejax at each run count, and one SB3 process."""
    f32 = {r["runs"]: r for r in rows if r.get("precision", "f32") == "f32"}
    if not (rejax or sb3) or not f32:
        return []
    lines = ["", "## Side by side with the peers (aero_jax in f32)", "",
             "| parallel runs | aero_jax s per iteration | rejax s per iteration | aero_jax / rejax speed | "
             "aero_jax / one SB3 process (env-steps/s) |", "|---|---|---|---|---|"]
    for n, r in f32.items():
        rj = rejax.get(n)
        cells = [str(n), f"{r['s_per_iteration']:.3f}",
                 f"{rj['s_per_iteration']:.3f}" if rj else "-",
                 f"**{rj['s_per_iteration'] / r['s_per_iteration']:.2f}x**" if rj else "-",
                 f"{r['steps_per_s'] / sb3:.0f}x" if sb3 else "-"]
        lines.append("| " + " | ".join(cells) + " |")
    if rejax:
        lines += ["", "rejax: `rejax.PPO` with SB3's shapes (2,048 steps, 10 epochs x 32 minibatches of 64, "
                      "64-64 tanh, clipping, GAE) on `aero_jax.gymnax` (New setting), `jit(vmap(train))` over the runs, "
                      "XLA's default CPU settings, evaluations left out."]
    if sb3:
        lines += ["", f"SB3 PPO at its defaults on the same dynamics (aero_jax.gym, 1 torch thread, one process): "
                      f"{sb3:,.0f} env-steps/s."]
    return lines


def _parts_lines(parts: dict | None, kernels: dict | None) -> list[str]:
    from aero_jax.tools.bench_parts import dot_floor_minutes

    lines = []
    if parts:
        first = next(iter(parts.values()))
        names = list(parts)
        lines += ["", f"## One iteration at {first['runs']} runs, by part (each jitted alone)", "",
                  "| part | " + " | ".join(f"{p} [s]" for p in names) + " | " + " | ".join(f"{p} share" for p in names) + " |",
                  "|---|" + "---|" * (2 * len(names))]
        for name, key in [("rollout (2,048 steps)", "rollout_s"), ("update (10 epochs x 32 minibatches)", "update_s"),
                          ("evaluation (800 steps, every 4.9 iterations)", "evaluation_s_per_iteration")]:
            totals = {p: v["rollout_s"] + v["update_s"] + v["evaluation_s_per_iteration"] for p, v in parts.items()}
            lines.append(f"| {name} | " + " | ".join(f"{parts[p][key]:.3f}" for p in names) + " | "
                         + " | ".join(f"{parts[p][key] / totals[p]:.0%}" for p in names) + " |")
    if kernels:
        r = kernels["runs"]
        lines += ["", f"## Code-level levers and the update's dots ({r} runs on one single-threaded device, "
                      "the per-device share of 150 runs)", "",
                  "| kernel | before | after | speed-up |", "|---|---|---|---|",
                  f"| epoch permutation of 2,048 (`jax.random.permutation` -> `permutation.permutation`) | "
                  f"{kernels['permutation_jax_ms']:.1f} ms | {kernels['permutation_aero_jax_ms']:.1f} ms | "
                  f"{kernels['permutation_jax_ms'] / kernels['permutation_aero_jax_ms']:.1f}x |",
                  f"| 64 x 64 layer, forward + weight gradient (autodiff -> `networks.dense`) | "
                  f"{kernels['hidden_layer_grad_autodiff_us']:.0f} us | {kernels['hidden_layer_grad_custom_vjp_us']:.0f} us | "
                  f"{kernels['hidden_layer_grad_autodiff_us'] / kernels['hidden_layer_grad_custom_vjp_us']:.2f}x |"]
        if "hidden_layer_grad_bf16_us" in kernels:
            lines.append(f"| 64 x 64 layer, forward + weight gradient (`networks.dense` -> `networks.dense_bf16`) | "
                         f"{kernels['hidden_layer_grad_custom_vjp_us']:.0f} us | {kernels['hidden_layer_grad_bf16_us']:.0f} us | "
                         f"{kernels['hidden_layer_grad_custom_vjp_us'] / kernels['hidden_layer_grad_bf16_us']:.2f}x |")
        lines += ["", "| batched dot [runs, 64, 64] x [runs, 64, 64] | GFLOPS on one core |", "|---|---|"]
        rates = {k.removeprefix("gflops "): v for k, v in kernels.items() if k.startswith("gflops ")}
        for name, v in rates.items():
            lines.append(f"| {name} | {v:.1f} |")
        f32_rates = {k: v for k, v in rates.items() if "bf16" not in k}
        best = max(f32_rates.values())
        lines += ["", f"The update's 64 x 64 dots alone (6 per run and minibatch: forward, input and weight "
                      f"gradient of the actor's and the critic's hidden layer) take "
                      f"**{dot_floor_minutes(best, CORES):.1f} min** of the full study at the best f32 rate above on "
                      f"all {CORES} cores."]
    return lines


def _plot(rows, rejax: dict, sb3: float | None, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for prec in dict.fromkeys(r.get("precision", "f32") for r in rows):
        rs = [r for r in rows if r.get("precision", "f32") == prec]
        ax.plot([r["runs"] for r in rs], [r["steps_per_s"] for r in rs], "o-", label=f"aero_jax ({prec})")
    if rejax:
        ns = sorted(rejax)
        ax.plot(ns, [rejax[n]["steps_per_s"] for n in ns], "s--", label="rejax PPO (vmap)")
    if sb3:
        ax.axhline(sb3, color="gray", ls=":", label="SB3 PPO, one process")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("parallel runs in one program")
    ax.set_ylabel("aggregate env-steps/s (with updates)")
    ax.set_title(machine()[:60], fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name("." + path.name)
    fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    tmp.replace(path)


def rerender(path: Path, out: Path) -> int:
    """``--rerender``: the report of a saved ``bench.json`` by the current report code, with its
    own command line and machine (the machine line is this one's: run it where it was measured)."""
    try:
        saved = json.loads(Path(path).read_text())
        rows = saved["rows"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        print(f"error: --rerender {path}: not a readable bench.json ({err})", file=sys.stderr)
        return 2
    if saved.get("machine") != machine():
        print(f"error: --rerender {path}: measured on {saved.get('machine')!r}, this is {machine()!r}",
              file=sys.stderr)
        return 2
    print(write_report(rows, _ordered(saved.get("levers") or {}, list(LEVERS)), saved.get("sb3_steps_per_s"), out,
                       _ordered(saved.get("components"), list(PRECISIONS)), _ordered(saved.get("kernels"), KERNEL_ORDER),
                       saved.get("rejax"), saved.get("studies"),
                       _ordered(saved.get("grouping"), [str(g) for g in GROUPINGS]), saved.get("command") or []))
    return 0


KERNEL_ORDER = ["runs", "permutation_jax_ms", "permutation_aero_jax_ms", "hidden_layer_grad_autodiff_us",
                "hidden_layer_grad_custom_vjp_us", "hidden_layer_grad_bf16_us",
                *[f"gflops {n}{b}" for b in ("", ", bf16 operands")
                  for n in ("forward x W", "input gradient g W^T", "weight gradient x^T g")]]
"""The order of :func:`bench_parts.kernel_times`'s keys (a key-sorted bench.json lost it)."""


def _ordered(d: dict | None, order: list[str]) -> dict | None:
    """``d`` with the keys of ``order`` first, in that order (the rest after, as they come)."""
    if d is None:
        return None
    rank = {k: i for i, k in enumerate(order)}
    return dict(sorted(d.items(), key=lambda kv: rank.get(str(kv[0]), len(rank))))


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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.bench", description=__doc__.split("\n")[0])
    p.add_argument("--runs", default=[1, 10, 50, 150], type=lambda t: _csv_list(t, int, what="run count"),
                   help="comma-separated parallel run counts (default 1,10,50,150)")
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
    args = p.parse_args(argv)
    precision = args.precision[0]
    if args.rerender:
        return rerender(args.rerender, args.out)
    if args.rejax_worker:
        print(json.dumps(rejax_worker(args.rejax_worker)))
        return 0
    if args.worker or args.parts_worker or args.kernels_worker:
        from aero_jax.tools import bench_parts

        if args.worker:
            devices = args.devices or parallel.default_host_devices(args.worker)
            print(json.dumps(worker(args.worker, devices, args.eigen == "single", not args.partitioner,
                                    args.minibatch_unroll, precision)))
            return 0
        parallel.configure_host_devices(args.devices or parallel.default_host_devices(STUDY_RUNS),
                                        single_threaded_eigen=args.eigen == "single")
        result = (bench_parts.component_times(args.parts_worker, precision) if args.parts_worker
                  else bench_parts.kernel_times(args.kernels_worker))
        print(json.dumps(result))
        return 0
    from aero_jax.config import ConfigError

    try:
        studies = [measured_study(d) for d in args.study]
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    rows, rejax = [], {}
    for prec in args.precision:
        for n in args.runs:
            rows.append(run_worker(n, args.devices or parallel.default_host_devices(n), args.eigen == "single",
                                   precision=prec))
            r = rows[-1]
            print(f"{n:4d} runs, {prec}: {r['steps_per_s']:10,.0f} env-steps/s, {r['s_per_iteration']:.3f} s/iteration, "
                  f"compile {r['compile_s']:.1f} s, peak {r['peak_rss_gib']:.2f} GiB", file=sys.stderr)
    if args.vs_rejax:
        for n in args.runs:
            row = run_rejax(n)
            if row is None:
                print("rejax is not installed (pip install -e '.[gymnax]'): no rejax rows", file=sys.stderr)
                break
            rejax[n] = row
            print(f"{n:4d} runs, rejax: {row['s_per_iteration']:.3f} s/iteration", file=sys.stderr)
    grouping = None
    if args.grouping:
        grouping = measure_grouping(args.grouping, args.eigen == "single", lambda m: print(m, file=sys.stderr))
    levers, parts, kernels = {}, None, None
    study_devices = args.devices or parallel.default_host_devices(STUDY_RUNS)
    if args.levers:
        default = next((r for r in rows if r["runs"] == STUDY_RUNS and r.get("precision") == "f32"), None)
        bf16 = next((r for r in rows if r["runs"] == STUDY_RUNS and r.get("precision") == "bf16"), None)
        for name, kw in LEVERS.items():
            flags, per_device, unroll = kw.get("xla_flags", ""), kw.get("per_device", True), kw.get("minibatch_unroll")
            same_setting = (not flags and per_device and unroll is None and kw["devices"] == study_devices
                            and kw["single_threaded_eigen"] == (args.eigen == "single"))
            measured = bf16 if kw.get("precision") == "bf16" else (default if "precision" not in kw else None)
            if same_setting and measured:
                levers[name] = measured  # the scaling series already measured this setting
            else:
                levers[name] = run_worker(STUDY_RUNS, kw["devices"], kw["single_threaded_eigen"], flags,
                                          per_device=per_device, minibatch_unroll=unroll,
                                          precision=kw.get("precision", "f32"))
            print(f"{name}: {levers[name]['s_per_iteration']:.3f} s/iteration", file=sys.stderr)
        parts = {prec: run_worker(STUDY_RUNS, study_devices, args.eigen == "single", kind="--parts-worker",
                                  precision=prec) for prec in dict.fromkeys(["f32", *args.precision])}
        kernels = run_worker(STUDY_RUNS // study_devices, 1, True, kind="--kernels-worker")
        print(f"components: {parts}\nkernels: {kernels}", file=sys.stderr)
    sb3 = sb3_steps_per_s() if args.vs_sb3 else None
    print(write_report(rows, levers, sb3, args.out, parts, kernels, rejax, studies, grouping))
    return 0


if __name__ == "__main__":
    sys.exit(main())
