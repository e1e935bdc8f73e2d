"""``python -m aero_jax.bench``: throughput of the compiled study, measured, not guessed.

For each number of parallel runs (default 1, 10, 50, 150, 300) a fresh worker process
compiles the sweep's chunk program (``runner.make_chunk_fn``: rollouts, PPO updates and the
in-graph evaluations, exactly what ``python -m aero_jax.sweep`` runs), times it, and reports

* aggregate env-steps/s including updates and evaluations (timed over iterations 5..9, which
  hold one evaluation: the study's ratio of 1 evaluation per 4.9 iterations);
* compile time (the first call minus one timed chunk);
* peak resident memory of the worker;
* the projected wall time of the full study (150 runs x 489 iterations) from the 150-run
  figure: compile + 489 x the time per iteration.

``--levers`` also times the 150-run program under the XLA CPU settings this project chose
between (and split by XLA's SPMD partitioner instead of written per device), side by side in
the same invocation, splits an iteration into rollout, update and evaluation, and times the
code-level levers and the update's dots on their own
(:mod:`aero_jax.tools.bench_parts`). ``--vs-sb3`` times SB3 PPO at its defaults on the same
dynamics (through ``aero_jax.gym``) when stable-baselines3 is installed.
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
    "three host devices per core, single-threaded Eigen, per-device program (aero_jax's default)": {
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
    init = jax.jit(jax.vmap(ppo.init_train_state, in_axes=(None, 0, 0)),
                   out_shardings=parallel.run_sharding(mesh))
    state = init(config, env_p, parallel.shard_runs(keys, mesh))
    chunk = runner.make_chunk_fn(config, CHUNK, mesh, per_device=per_device)

    t0 = time.perf_counter()
    state, m = chunk(env_p, state, jnp.int32(0))
    jax.block_until_ready(m)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, m = chunk(env_p, state, jnp.int32(CHUNK))
    jax.block_until_ready(m)
    timed = time.perf_counter() - t0
    if getattr(chunk, "_cache_size", lambda: 1)() > 1:  # a recompilation would be in the timed call
        raise RuntimeError("the chunk program recompiled on its second call")
    assert int(np.asarray(m.eval_step)[0].max()) > 0, "the timed chunk must hold an evaluation"
    per_iteration = timed / CHUNK
    return {
        "runs": n_runs, "devices": len(jax.devices()), "device_kind": jax.devices()[0].device_kind,
        "single_threaded_eigen": single_threaded_eigen,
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


def write_report(rows: list[dict], levers: dict, sb3: float | None, out: Path, parts: dict | None = None,
                 kernels: dict | None = None) -> str:
    from aero_jax.sweep.checkpoint import atomic_write_json, atomic_write_text

    out.mkdir(parents=True, exist_ok=True)
    study = next((r for r in rows if r["runs"] == STUDY_RUNS), None)
    kinds = sorted({r["device_kind"] for r in rows if "device_kind" in r}) or ["unknown"]
    lines = [f"# aero_jax benchmark", "", f"Machine: {machine()}; XLA devices: {', '.join(kinds)}.", f"Command: `python -m aero_jax.bench "
             f"{' '.join(sys.argv[1:])}`; every row is one fresh process, all measured in this one run.", "",
             "| parallel runs | XLA devices | env-steps/s (aggregate, with updates and evaluations) | s per PPO iteration | compile [s] | peak RSS [GiB] |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['runs']} | {r.get('devices', '?')} | {r['steps_per_s']:,.0f} | {r['s_per_iteration']:.3f} | "
                     f"{r['compile_s']:.1f} | {r['peak_rss_gib']:.2f} |")
    if study:
        proj = study["compile_s"] + STUDY_ITERATIONS * study["s_per_iteration"]
        lines += ["", f"Projected full study ({STUDY_RUNS} runs x {STUDY_ITERATIONS} iterations): "
                      f"**{proj / 60:.1f} min** (compile + {STUDY_ITERATIONS} x {study['s_per_iteration']:.2f} s)."]
        one = next((r for r in rows if r["runs"] == 1), None)
        if one:
            lines.append(f"150 runs in one program against 1 run: {study['steps_per_s'] / one['steps_per_s']:.1f}x "
                         f"the aggregate throughput.")
    if sb3 is not None:
        lines += ["", f"SB3 PPO at its defaults on the same dynamics (aero_jax.gym, 1 torch thread, one process): "
                      f"{sb3:,.0f} env-steps/s."]
        if study:
            lines.append(f"Ratio, aero_jax at {STUDY_RUNS} runs (aggregate) to one SB3 process: "
                         f"{study['steps_per_s'] / sb3:.0f}x.")
    if levers:
        base = levers[next(iter(levers))]["s_per_iteration"]
        lines += ["", f"## XLA CPU levers, {STUDY_RUNS} runs, side by side", "",
                  "| setting | s per iteration | speed-up vs the first row |", "|---|---|---|"]
        for name, r in levers.items():
            lines.append(f"| {name} | {r['s_per_iteration']:.3f} | {base / r['s_per_iteration']:.2f}x |")
    lines += _parts_lines(parts, kernels)
    text = "\n".join(lines) + "\n"
    atomic_write_text(out / "bench.md", text)
    atomic_write_json(out / "bench.json", {"machine": machine(), "rows": rows, "levers": levers, "sb3_steps_per_s": sb3,
                                           "components": parts, "kernels": kernels})
    _plot(rows, out / "scaling.png")
    return text


def _parts_lines(parts: dict | None, kernels: dict | None) -> list[str]:
    from aero_jax.tools.bench_parts import dot_floor_minutes

    lines = []
    if parts:
        total = parts["rollout_s"] + parts["update_s"] + parts["evaluation_s_per_iteration"]
        lines += ["", f"## One iteration at {parts['runs']} runs, by part (each jitted alone)", "",
                  "| part | s per iteration | share |", "|---|---|---|"]
        for name, key in [("rollout (2,048 steps)", "rollout_s"), ("update (10 epochs x 32 minibatches)", "update_s"),
                          ("evaluation (800 steps, every 4.9 iterations)", "evaluation_s_per_iteration")]:
            lines.append(f"| {name} | {parts[key]:.3f} | {parts[key] / total:.0%} |")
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
                  f"{kernels['hidden_layer_grad_autodiff_us'] / kernels['hidden_layer_grad_custom_vjp_us']:.2f}x |",
                  "", "| batched dot [runs, 64, 64] x [runs, 64, 64] | GFLOPS on one core |", "|---|---|"]
        rates = {k.removeprefix("gflops "): v for k, v in kernels.items() if k.startswith("gflops ")}
        for name, v in rates.items():
            lines.append(f"| {name} | {v:.1f} |")
        best = max(rates.values())
        lines += ["", f"The update's 64 x 64 dots alone (6 per run and minibatch: forward, input and weight "
                      f"gradient of the actor's and the critic's hidden layer) take "
                      f"**{dot_floor_minutes(best, CORES):.1f} min** of the full study at the best rate above on "
                      f"all {CORES} cores."]
    return lines


def _plot(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    x = [r["runs"] for r in rows]
    ax.plot(x, [r["steps_per_s"] for r in rows], "o-")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("parallel runs in one program")
    ax.set_ylabel("aggregate env-steps/s (with updates, evaluations)")
    ax.set_title(machine()[:60], fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name("." + path.name)
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.bench", description=__doc__.split("\n")[0])
    p.add_argument("--runs", default="1,10,50,150,300", help="comma-separated parallel run counts")
    p.add_argument("--levers", action="store_true", help="also time the XLA CPU settings side by side")
    p.add_argument("--vs-sb3", action="store_true", help="also time SB3 PPO (needs stable-baselines3)")
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--devices", type=int, help=argparse.SUPPRESS)  # default: what the sweep would use
    p.add_argument("--eigen", choices=["single", "multi"], default="single", help=argparse.SUPPRESS)
    p.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    p.add_argument("--partitioner", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--minibatch-unroll", type=int, help=argparse.SUPPRESS)
    p.add_argument("--precision", choices=["f32", "bf16"], default="f32",
                   help="matmul precision of the scaling series (PPOConfig.precision)")
    p.add_argument("--parts-worker", type=int, help=argparse.SUPPRESS)
    p.add_argument("--kernels-worker", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker or args.parts_worker or args.kernels_worker:
        from aero_jax.tools import bench_parts

        if args.worker:
            devices = args.devices or parallel.default_host_devices(args.worker)
            print(json.dumps(worker(args.worker, devices, args.eigen == "single", not args.partitioner,
                                    args.minibatch_unroll, args.precision)))
            return 0
        parallel.configure_host_devices(args.devices or parallel.default_host_devices(STUDY_RUNS),
                                        single_threaded_eigen=args.eigen == "single")
        result = (bench_parts.component_times(args.parts_worker) if args.parts_worker
                  else bench_parts.kernel_times(args.kernels_worker))
        print(json.dumps(result))
        return 0
    rows = []
    for n in [int(x) for x in args.runs.split(",")]:
        rows.append(run_worker(n, args.devices or parallel.default_host_devices(n), args.eigen == "single",
                               precision=args.precision))
        print(f"{n:4d} runs: {rows[-1]['steps_per_s']:10,.0f} env-steps/s, {rows[-1]['s_per_iteration']:.3f} s/iteration, "
              f"compile {rows[-1]['compile_s']:.1f} s, peak {rows[-1]['peak_rss_gib']:.2f} GiB", file=sys.stderr)
    levers, parts, kernels = {}, None, None
    study_devices = args.devices or parallel.default_host_devices(STUDY_RUNS)
    if args.levers:
        default = next((r for r in rows if r["runs"] == STUDY_RUNS), None)
        for name, kw in LEVERS.items():
            flags, per_device, unroll = kw.get("xla_flags", ""), kw.get("per_device", True), kw.get("minibatch_unroll")
            if (default and not flags and per_device and unroll is None and "precision" not in kw
                    and kw["devices"] == study_devices
                    and kw["single_threaded_eigen"] == (args.eigen == "single")):
                levers[name] = default  # the scaling series already measured this setting
            else:
                levers[name] = run_worker(STUDY_RUNS, kw["devices"], kw["single_threaded_eigen"], flags,
                                          per_device=per_device, minibatch_unroll=unroll,
                                          precision=kw.get("precision", "f32"))
            print(f"{name}: {levers[name]['s_per_iteration']:.3f} s/iteration", file=sys.stderr)
        parts = run_worker(STUDY_RUNS, study_devices, args.eigen == "single", kind="--parts-worker")
        kernels = run_worker(STUDY_RUNS // study_devices, 1, True, kind="--kernels-worker")
        print(f"components: {parts}\nkernels: {kernels}", file=sys.stderr)
    sb3 = sb3_steps_per_s() if args.vs_sb3 else None
    print(write_report(rows, levers, sb3, args.out, parts, kernels))
    return 0


if __name__ == "__main__":
    sys.exit(main())
