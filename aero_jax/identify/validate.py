"""The loop closed on the hardware twin: ``results/reference/identification``.

    python -m aero_jax.identify.validate --out results/reference/identification [--seeds 3 --steps 150000]

1. excite the twin (:mod:`aero_jax.hardware.excite`, FakeClock) whose plant differs from the
   nominal one by ``TRUTH`` (thrust x0.8, damping x1.5, centre-of-mass offset x1.3, rotor lag
   via ``Jprop`` x1.3), with its encoder noise, quantisation and 20 ms latency;
2. identify the default fields from that log (``identified_plant.toml``, ``fit.png``);
3. ``params.png``: identified against true values with 2-sigma bars;
4. train PPO (New setting with action penalty) on the nominal and on the identified model,
   ``--seeds`` seeds each, in one ``jax.jit(jax.vmap(ppo.train))``, and evaluate each final
   policy on the true plant (``evaluation.evaluate`` with the twin's Aero2Params):
   ``closed_loop.png``;
5. ``summary.json``: every number the README quotes.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import time
from pathlib import Path

import jax
import numpy as np

from aero_jax.hardware.excite import ExciteConfig, run_excite
from aero_jax.hardware.realtime import FakeClock
from aero_jax.hardware.safety import SafetyConfig
from aero_jax.hardware.sim import SimBackend, SimConfig, with_mismatch
from aero_jax.identify.report import plot_fit, write_plant_toml
from aero_jax.identify.run import identify
from aero_jax.learner import ppo
from aero_jax.store.files import atomic_save_figure, atomic_write_text, pyplot
from aero_jax.task import env as env_lib
from aero_jax.task import evaluation

TRUTH = {"thrust_scale": 0.8, "Dp": 1.5, "Dm": 1.3, "Jprop": 1.3}
"""The twin's mismatch: factors on the nominal Aero2Params fields."""
PRESET = "new_setting+action_penalty"


def _run_excitation(out: Path, seconds: float, seed: int):
    """The excitation experiment on the twin with the plant ``TRUTH`` (its summary dict)."""
    plant = env_lib.make_params("baseline").plant
    clock = FakeClock()
    cfg = SimConfig(mismatch=dict(TRUTH), seed=seed)  # default noise, quantisation, latency
    backend = SimBackend(plant, clock, cfg)
    info = {
        "name": "sim",
        "realtime": False,
        "sensor_noise_deg": math.degrees(cfg.sensor_noise_std),
        "quantize": cfg.quantize,
        "latency_s": cfg.latency_s,
        "mismatch": cfg.mismatch,
        "seed": seed,
    }
    safety = SafetyConfig(max_voltage=24.0, pitch_limit=math.radians(55.0))
    return run_excite(backend, clock, safety, out, ExciteConfig(seconds=seconds, seed=seed), plant, info)


def _plot_params(path, report, truth_plant, nominal_plant):
    """Identified against true values of the fitted fields (over nominal), 2-sigma bars."""
    plt = pyplot()
    ident = report["identification"]
    names = ident["fitted"]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    x = np.arange(len(names))
    nom = np.array([float(getattr(nominal_plant, n)) for n in names])
    val = np.array([report["plant"][n] for n in names]) / nom
    std = np.array([ident["std"][n] for n in names]) / nom
    tru = np.array([float(getattr(truth_plant, n)) for n in names]) / nom
    ax.bar(x - 0.2, tru, 0.4, label="truth (twin)", color="0.7")
    ax.bar(x + 0.2, val, 0.4, yerr=2 * std, capsize=4, label="identified (2 sigma)", color="C0")
    ax.axhline(1.0, color="k", lw=0.8, ls="--", label="nominal")
    ax.set_xticks(x, names)
    ax.set_ylabel("value / nominal")
    ax.set_title("identified vs true plant of the twin")
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=110)


def _train_and_evaluate(plant_file, truth_plant, seeds: int, steps: int):
    """Deviation [deg] and voltage [V] on the true plant of policies trained on the nominal and
    on the identified model: ``{"nominal": {...}, "identified": {...}}``, plus traces."""
    models = {"nominal": env_lib.make_params(PRESET), "identified": env_lib.make_params(PRESET, plant_file=plant_file)}
    n_steps = ppo.PPOConfig().n_steps
    per_run = math.ceil(steps / n_steps) * n_steps  # one EvalCallback run, at the end
    config = ppo.PPOConfig.from_defaults(where="validate", total_timesteps=steps, eval_freq=per_run)
    names = list(models)
    eps = env_lib.stack([models[n] for n in names for _ in range(seeds)])
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    keys = jax.numpy.concatenate([keys] * len(names))  # the same seeds for both models
    t0 = time.time()
    state, _ = jax.jit(jax.vmap(lambda e, k: ppo.train(config, e, k)))(eps, keys)
    true_env = models["nominal"].replace(plant=truth_plant)

    def on(params, ep):
        m, trace = evaluation.evaluate(ppo.deterministic_policy(params), ep)
        return m, trace

    m_true, tr_true = jax.jit(jax.vmap(lambda p: on(p, true_env)))(state.params)
    m_own, _ = jax.jit(jax.vmap(on))(state.params, eps)
    wall = time.time() - t0
    out = {}
    for i, n in enumerate(names):
        sl = slice(i * seeds, (i + 1) * seeds)
        out[n] = {
            "deviation_deg_true_plant": [float(v) for v in m_true.deviation_deg[sl]],
            "voltage_true_plant": [float(v) for v in m_true.voltage[sl]],
            "crashed_true_plant": [bool(v) for v in m_true.crashed[sl]],
            "deviation_deg_own_model": [float(v) for v in m_own.deviation_deg[sl]],
            "traces": {
                "theta": np.asarray(tr_true.theta[sl]),
                "target": np.asarray(tr_true.target[sl]),
                "voltage": np.asarray(tr_true.voltage[sl]),
            },
        }
        out[n]["mean_deviation_deg_true_plant"] = float(np.mean(out[n]["deviation_deg_true_plant"]))
        out[n]["mean_voltage_true_plant"] = float(np.mean(out[n]["voltage_true_plant"]))
    return out, {"steps_per_run": config.steps_per_run, "seeds": seeds, "wall_s": wall}


def _plot_closed_loop(path, results):
    """Each policy's deviation on the true plant and the best seed's evaluation trace."""
    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 3.8), width_ratios=(1, 2.4))
    colors = {"nominal": "C3", "identified": "C0"}
    for j, (n, r) in enumerate(results.items()):
        d = r["deviation_deg_true_plant"]
        ax1.scatter(np.full(len(d), j), d, color=colors[n])
        ax1.hlines(np.mean(d), j - 0.25, j + 0.25, color=colors[n])
        best = int(np.argmin(d))
        tr = r["traces"]
        t = np.arange(tr["theta"].shape[1]) * 0.1
        if j == 0:
            ax2.plot(t, np.degrees(tr["target"][best]), color="k", lw=0.8, label="target")
        ax2.plot(
            t,
            np.degrees(tr["theta"][best]),
            color=colors[n],
            lw=1,
            label=f"trained on {n} (best seed, {d[best]:.2f} deg)",
        )
    ax1.set_xticks(range(len(results)), [f"trained on\n{n}" for n in results])
    ax1.set_ylabel("mean |theta - r| on the true plant [deg]")
    ax1.set_xlim(-0.6, len(results) - 0.4)
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("pitch [deg]")
    ax2.legend(fontsize=8, loc="lower left")
    ax2.set_title("evaluation profile on the mismatched twin")
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m aero_jax.identify.validate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default="results/reference/identification")
    p.add_argument("--seconds", type=float, default=180.0, help="excitation time [s]")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--steps", type=int, default=150_000, help="PPO steps per run")
    p.add_argument("--sim-seed", type=int, default=0)
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    excite_dir = out / "excite_log"
    shutil.rmtree(excite_dir, ignore_errors=True)  # a fresh, deterministic experiment
    excitation = _run_excitation(excite_dir, args.seconds, args.sim_seed)
    t_excite = time.time() - t0

    nominal_plant = env_lib.make_params("baseline").plant
    truth_plant = with_mismatch(nominal_plant, TRUTH)
    t1 = time.time()
    report = identify([excite_dir])
    t_identify = time.time() - t1
    plant_file = out / "identified_plant.toml"
    write_plant_toml(plant_file, report, f"python -m aero_jax.identify {excite_dir} --out {plant_file} --plot")
    plot_fit(out / "fit.png", report)
    _plot_params(out / "params.png", report, truth_plant, nominal_plant)

    closed, train_info = _train_and_evaluate(plant_file, truth_plant, args.seeds, args.steps)
    _plot_closed_loop(out / "closed_loop.png", closed)
    ident = report["identification"]
    summary = {
        "truth_factors": TRUTH,
        "excitation": excitation,
        "parameters": {
            n: {
                "nominal": float(getattr(nominal_plant, n)),
                "truth": float(getattr(truth_plant, n)),
                "identified": report["plant"][n],
                "std": ident["std"][n],
                "error_over_std": (report["plant"][n] - float(getattr(truth_plant, n))) / ident["std"][n],
                "relative_error": report["plant"][n] / float(getattr(truth_plant, n)) - 1.0,
            }
            for n in ident["fitted"]
        },
        "not_identifiable": ident["not_identifiable"],
        "error_deg": ident["error_deg"],
        "closed_loop": {n: {k: v for k, v in r.items() if k != "traces"} for n, r in closed.items()},
        "training": train_info,
        "wall_s": {
            "excite": t_excite,
            "identify": t_identify,
            "train_and_eval": train_info["wall_s"],
            "total": time.time() - t0,
        },
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    print(
        json.dumps(
            {
                "parameters": summary["parameters"],
                "error_deg": summary["error_deg"],
                "mean_deviation_deg_true_plant": {n: r["mean_deviation_deg_true_plant"] for n, r in closed.items()},
                "wall_s": summary["wall_s"],
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
