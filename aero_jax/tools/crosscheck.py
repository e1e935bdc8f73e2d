"""Cross-check: Stable-Baselines3 PPO against aero_jax PPO on the same formulations.

    python -m aero_jax.crosscheck [--steps 200000] [--seeds 5] [--jobs 2]
        [--arms baseline,baseline+norm,new_setting+action_penalty] [--out results/crosscheck]

The arms are those of ``sweeps/ablations.toml`` (preset and overrides, read with
:func:`aero_jax.sweep.spec.load`); the statistics are the sweep report's
(:class:`aero_jax.sweep.report.ArmStats`, :func:`aero_jax.sweep.report.z_score`).

Both trainers run SB3's defaults on the same plant and formulation and are scored by the same
evaluation, so any difference between them is a difference of PPO semantics (or chance):

* **SB3**: ``PPO("MlpPolicy", env, seed=s)`` on :class:`aero_jax.gym.Aero2PitchEnv` (SB3 wraps
  it in Monitor and DummyVecEnv itself). An EvalCallback-equivalent callback fires when
  ``num_timesteps % eval_freq == 0`` inside ``collect_rollouts`` (as EvalCallback does with one
  env) and runs the deterministic policy (``model.predict(obs, deterministic=True)``: the
  Gaussian mean clipped to the Box) for 800 steps on a gym env built from
  :func:`aero_jax.task.evaluation.eval_params` (the Baseline's fixed profile from 0 degrees, the
  arm's own scaling, no action penalty). The trace goes through
  :func:`aero_jax.task.evaluation.metrics`, the definition the JAX side uses.
* **aero_jax**: ``jax.jit(jax.vmap(ppo.train, (None, None, 0)))`` over the seeds; its
  in-graph evaluation is ``evaluation.evaluate`` at the same steps.

Every finished run is stored at once in ``--out/runs/`` (one JSON file per SB3 seed, one per
arm for the vmapped aero_jax seeds; atomic writes) and is not trained again by a later call with
the same ``--steps`` and ``--eval-freq``: an interrupted cross-check resumes where it stopped.
The records do not know the code that made them: after changing a trainer, delete its
``runs/*__<trainer>*.json`` to train it again.
``--jobs N`` trains N SB3 runs at a time in separate processes (SB3 is one sequential Python
loop per run, so this is how it uses more than one core).

Outputs in ``--out``:

* ``curves.png``: mean +- std over seeds of the evaluation deviation and voltage against env
  steps, both trainers, one column per arm;
* ``curves.csv``: every evaluation of every run (``arm,trainer,seed,step,deviation,voltage,crashed``);
* ``table.csv``: ``arm,trainer,seeds,steps_to_4_mean,steps_to_4_std,success_rate,
  deviation_mean,deviation_std,voltage_mean,voltage_std``. Steps to 4 degrees is the first
  evaluation step at or under 4 degrees, averaged over the runs that reach it (the paper's
  convention: its Table 2 shows "940000 +- 0 (10 %)" for one run of ten), success_rate the
  fraction that do. Deviation and voltage are those of the last evaluation. Standard
  deviations are population ones (ddof=0), which reproduce the paper's Table 2 (e.g.
  886667 +- 26247 from three runs);
* ``z.csv``: ``arm,z_steps,z_deviation,z_voltage`` with the paper's
  ``z = (mu_SB3 - mu_aero_jax) / sqrt(s_SB3^2 + s_aero_jax^2)``; the issue's bar is |z| < 1;
  ``nan`` where z is undefined (as in the sweep report: a missing mean, or both spreads zero);
* ``manifest.json``: arguments, versions, PPO config, timings.

Runtime: the SB3 side dominates (one torch thread and a jitted JAX step per env step in each
process); see ``manifest.json`` of a run for the measured rates.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import dataclasses
import functools
import io
import json
import math
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from aero_jax.learner import ppo
from aero_jax.store import provenance
from aero_jax.store.files import atomic_save_figure, atomic_write_json, atomic_write_text, pyplot, read_json
from aero_jax.sweep import report, spec
from aero_jax.task import evaluation
from aero_jax.task.env import EnvParams

SWEEP = "ablations"
"""The sweep file the arms come from (``sweeps/ablations.toml``): its arms, presets and overrides."""
ARMS = ("baseline", "baseline+norm", "new_setting+action_penalty")
"""The arms cross-checked by default, by their names in :data:`SWEEP`; ``--arms`` takes any of its arms."""

TRAINERS = ("sb3", "aero_jax")
THRESHOLD_DEG = evaluation.THRESHOLD_DEG
SB3_PACKAGES = ("stable_baselines3", "torch", "gymnasium")
"""The SB3 side's packages, whose versions the manifest records beside the floor's."""


@functools.cache
def _sweep():
    return spec.load(SWEEP)


def _arm_spec(arm: str) -> spec.ArmSpec:
    """The arm ``arm`` of :data:`SWEEP`; ``ValueError`` naming the valid arms if it has none."""
    sweep = _sweep()
    if arm not in sweep.arm_names:
        raise ValueError(f"unknown arm {arm!r}; valid arms (sweeps/{SWEEP}.toml): {', '.join(sweep.arm_names)}")
    return sweep.arm(arm)


def arm_params(arm: str) -> EnvParams:
    return _arm_spec(arm).env_params(where=f"crosscheck arm {arm!r}")


@dataclasses.dataclass
class Curves:
    """Evaluations of one trainer on one arm: ``step [E]``, the rest ``[seeds, E]``."""

    step: np.ndarray
    deviation: np.ndarray  # [deg]
    voltage: np.ndarray  # [V]
    crashed: np.ndarray  # bool
    seconds: float  # wall time of the training (all seeds)


# --------------------------------------------------------------------------------------
# aero_jax
# --------------------------------------------------------------------------------------


# Module level, so that the arms (same shapes, params traced) share one compilation.
_train_seeds = jax.jit(jax.vmap(ppo.train, (None, None, 0)))


def run_aero_jax(config: ppo.PPOConfig, params: EnvParams, seeds: int) -> Curves:
    """All seeds of one arm in one compiled, vmapped ``ppo.train``; seed ``i`` is
    ``jax.random.PRNGKey(i)``. ``seconds`` includes the compilation on the first arm."""
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(seeds)])
    start = time.perf_counter()
    _, m = jax.block_until_ready(_train_seeds(config, params, keys))
    seconds = time.perf_counter() - start
    step = np.asarray(m.eval_step[0])
    has = step >= 0
    return Curves(
        step=step[has],
        deviation=np.asarray(m.eval_deviation)[:, has],
        voltage=np.asarray(m.eval_voltage)[:, has],
        crashed=np.asarray(m.eval_crashed)[:, has],
        seconds=seconds,
    )


# --------------------------------------------------------------------------------------
# SB3
# --------------------------------------------------------------------------------------


def profile_evaluation(predict, eval_env, params: EnvParams) -> evaluation.EvalMetrics:
    """The 80 s profile on the gym env ``eval_env`` (built from ``evaluation.eval_params``)
    with ``predict(obs [3]) -> action [1]``, scored by ``evaluation.metrics``.

    ``evaluation.rollout`` does not reset at a crash but scores every later step as a crash;
    the gym env must not be stepped past its end, so the remaining steps are filled as
    crashed (their values do not enter the metrics).
    """
    n = evaluation.EVAL_STEPS
    theta, target, voltage = np.zeros(n, np.float32), np.zeros(n, np.float32), np.zeros(n, np.float32)
    crashed = np.zeros(n, bool)
    obs, _ = eval_env.reset(seed=0)  # the profile has no randomness; the seed pins it anyway
    for t in range(n):
        obs, _, terminated, truncated, info = eval_env.step(predict(obs))
        theta[t], target[t], voltage[t] = info["theta"], info["target"], info["voltage"]
        if terminated:
            crashed[t:] = True
            break
        if truncated and t != n - 1:
            raise RuntimeError("the evaluation env truncated before 800 steps")
    trace = evaluation.EvalTrace(
        theta=jnp.asarray(theta), target=jnp.asarray(target), voltage=jnp.asarray(voltage), crashed=jnp.asarray(crashed)
    )
    return evaluation.metrics(trace, evaluation.eval_params(params))


def run_sb3(params: EnvParams, steps: int, seed: int, eval_freq: int):
    """One SB3 ``PPO.learn(steps)`` at the defaults; ``(steps [E], dev [E], volt [E], crashed
    [E], seconds)``."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from aero_jax.gym import Aero2PitchEnv

    train_env = Aero2PitchEnv(params=params)
    eval_env = Aero2PitchEnv(params=evaluation.eval_params(params))

    class ProfileEval(BaseCallback):
        """EvalCallback's timing (``n_calls % eval_freq == 0``, one env), our profile."""

        def __init__(self):
            super().__init__()
            self.rows = []

        def _on_step(self) -> bool:
            if self.n_calls % eval_freq == 0:
                predict = lambda obs: self.model.predict(obs, deterministic=True)[0]  # noqa: E731
                m = profile_evaluation(predict, eval_env, params)
                self.rows.append((self.num_timesteps, float(m.deviation_deg), float(m.voltage), bool(m.crashed)))
            return True

    callback = ProfileEval()
    model = PPO("MlpPolicy", train_env, seed=seed, device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=steps, callback=callback)
    seconds = time.perf_counter() - start
    rows = np.array(callback.rows, dtype=np.float64).reshape(-1, 4)
    return rows[:, 0].astype(np.int64), rows[:, 1], rows[:, 2], rows[:, 3].astype(bool), seconds


def _run_sb3_job(params: EnvParams, steps: int, seed: int, eval_freq: int, torch_threads: int, path: str) -> dict:
    """One SB3 run in a worker process; its record is written to ``path`` before returning."""
    import torch

    torch.set_num_threads(torch_threads)
    step, dev, volt, crashed, seconds = run_sb3(params, steps, seed, eval_freq)
    record = {
        "step": step.tolist(),
        "deviation": dev.tolist(),
        "voltage": volt.tolist(),
        "crashed": crashed.tolist(),
        "seconds": seconds,
    }
    atomic_write_json(path, {"key": _run_key(steps, eval_freq), **record})
    return record


def _run_key(steps: int, eval_freq: int) -> dict:
    """What a stored run must match to be reused (the arm and seed are in its file name)."""
    return {"steps": steps, "eval_freq": eval_freq}


def _load_run(path: Path, steps: int, eval_freq: int) -> dict | None:
    """The stored run at ``path`` if it was trained with this budget (None: train it)."""
    if not path.exists():
        return None
    record = read_json(path, "a stored cross-check run")
    return record if record.get("key") == _run_key(steps, eval_freq) else None


def _curves(records: list[dict]) -> Curves:
    step = np.asarray(records[0]["step"], np.int64)
    for r in records:
        assert np.array_equal(r["step"], step), "runs evaluated at different steps"
    return Curves(
        step=step,
        deviation=np.array([r["deviation"] for r in records], np.float64).reshape(len(records), -1),
        voltage=np.array([r["voltage"] for r in records], np.float64).reshape(len(records), -1),
        crashed=np.array([r["crashed"] for r in records], bool).reshape(len(records), -1),
        seconds=float(sum(r["seconds"] for r in records)),
    )


def _run_sb3_all(
    params: dict[str, EnvParams],
    steps: int,
    seeds: int,
    eval_freq: int,
    runs_dir: Path,
    jobs: int,
    torch_threads: int,
    log,
) -> dict[str, Curves]:
    """Every (arm, seed) SB3 run not stored yet in ``runs_dir``, ``jobs`` at a time (spawned
    processes: forking a process that has started JAX's threads is unsafe)."""
    paths = {(a, s): runs_dir / f"{a}__sb3__seed{s}.json" for a in params for s in range(seeds)}
    records = {k: r for k, p in paths.items() if (r := _load_run(p, steps, eval_freq)) is not None}
    todo = [k for k in paths if k not in records]
    if records:
        log(f"  sb3: {len(records)} runs stored in {runs_dir}, {len(todo)} to train")
    start, done = time.perf_counter(), 0

    def finished(key, record):
        nonlocal done
        done += 1
        records[key] = record
        elapsed = time.perf_counter() - start
        eta = elapsed / done * (len(todo) - done)
        log(
            f"  sb3 {key[0]} seed {key[1]}: {record['seconds']:.0f} s ({steps / record['seconds']:.0f} steps/s), "
            f"final deviation {record['deviation'][-1] if record['deviation'] else float('nan'):.2f} deg "
            f"[{done}/{len(todo)}, ETA {eta / 60:.0f} min]"
        )

    if jobs <= 1:
        for key in todo:
            finished(key, _run_sb3_job(params[key[0]], steps, key[1], eval_freq, torch_threads, str(paths[key])))
    elif todo:
        import multiprocessing

        with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {
                pool.submit(_run_sb3_job, params[k[0]], steps, k[1], eval_freq, torch_threads, str(paths[k])): k
                for k in todo
            }
            for fut in concurrent.futures.as_completed(futures):
                finished(futures[fut], fut.result())
    return {a: _curves([records[(a, s)] for s in range(seeds)]) for a in params}


# --------------------------------------------------------------------------------------
# Statistics and outputs
# --------------------------------------------------------------------------------------


def arm_stats(arm: str, c: Curves) -> report.ArmStats:
    """The sweep report's statistics of one trainer's runs on ``arm`` (the module docstring)."""
    n = c.deviation.shape[0]
    steps = ppo.steps_to_threshold(np.broadcast_to(c.step, c.deviation.shape), c.deviation, THRESHOLD_DEG)

    def final(x):  # the last evaluation of each run
        return x[:, -1] if x.shape[1] else np.full(n, np.nan)

    return report.ArmStats(
        arm=arm, label=arm, reference=None, seeds=n, steps=steps, deviation=final(c.deviation), voltage=final(c.voltage)
    )


def summarize(c: Curves) -> dict:
    """The table's statistics of one trainer on one arm, from :func:`arm_stats` (NaN where the
    report has none: no run reached 4 degrees)."""
    s = arm_stats("", c)
    (sm, ss), (dm, ds), (vm, vs) = s.steps_stats(), s.stats(s.deviation), s.stats(s.voltage)
    nan = lambda v: math.nan if v is None else v  # noqa: E731
    return {
        "seeds": s.seeds,
        "steps_to_4_mean": nan(sm),
        "steps_to_4_std": nan(ss),
        "success_rate": s.success_rate,
        "deviation_mean": dm,
        "deviation_std": ds,
        "voltage_mean": vm,
        "voltage_std": vs,
    }


TABLE_COLUMNS = ["arm", "trainer", "seeds", *report.ARM_COLUMNS]
Z_COLUMNS = ["arm", "z_steps", "z_deviation", "z_voltage"]


def _write_csv(path: Path, columns, rows) -> None:
    """``rows`` (dicts) as CSV, floats to 6 significant digits; written atomically."""
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=columns)
    w.writeheader()
    for row in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    atomic_write_text(path, buf.getvalue())


def plot_curves(results: dict, path: Path, threshold: float = THRESHOLD_DEG) -> None:
    """One column per arm: mean +- std (over seeds) of the evaluation deviation (top) and of
    the mean |voltage| (bottom) against env steps, both trainers."""
    plt = pyplot()
    from matplotlib.ticker import FuncFormatter

    arms = list(results)
    fig, axes = plt.subplots(2, len(arms), figsize=(5.2 * len(arms), 7), squeeze=False, sharex=True)
    colors = {"sb3": "C0", "aero_jax": "C1"}
    labels = {"sb3": "SB3 PPO (torch, gym env)", "aero_jax": "aero_jax PPO (JAX)"}
    for j, arm in enumerate(arms):
        for trainer, c in results[arm].items():
            if c.deviation.shape[1] == 0:
                continue
            for row, (values, floor) in enumerate([(c.deviation, 1e-2), (c.voltage, 0.0)]):
                mean, std = values.mean(0), values.std(0)
                axes[row][j].plot(
                    c.step, mean, color=colors[trainer], label=f"{labels[trainer]}, {values.shape[0]} seeds"
                )
                axes[row][j].fill_between(
                    c.step, np.maximum(mean - std, floor), mean + std, color=colors[trainer], alpha=0.2
                )
        axes[0][j].axhline(threshold, color="k", ls="--", lw=0.8)
        axes[0][j].set_yscale("log")
        axes[0][j].set_title(arm)
        axes[1][j].set_xlabel("env steps")
        axes[1][j].xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:.0f}k"))
        for row in range(2):
            axes[row][j].grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel("evaluation deviation [deg] (mean +- std)")
    axes[1][0].set_ylabel("evaluation mean |voltage| [V] (mean +- std)")
    axes[0][0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    atomic_save_figure(fig, path, dpi=120)  # a reader never sees half a PNG


def _log(message: str) -> None:
    print(message, flush=True)


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked; ``arms`` and ``trainers`` as lists (the arm names are checked
    by :func:`arm_params`)."""
    parser = argparse.ArgumentParser(description="SB3 PPO vs aero_jax PPO on the same formulations.")
    parser.add_argument("--steps", type=int, default=200_000, help="env steps per run (SB3 total_timesteps)")
    parser.add_argument("--seeds", type=int, default=5, help="seeds per arm and trainer (0..N-1)")
    parser.add_argument(
        "--arms", default=",".join(ARMS), help=f"comma-separated arms of sweeps/{SWEEP}.toml (default {','.join(ARMS)})"
    )
    parser.add_argument("--trainers", default=",".join(TRAINERS), help="comma-separated; sb3, aero_jax")
    parser.add_argument(
        "--eval-freq", type=int, default=None, help="evaluation period [env steps]; default PPOConfig.eval_freq (10000)"
    )
    parser.add_argument(
        "--torch-threads",
        type=int,
        default=1,
        help="torch intra-op threads for SB3 (1: SB3 on a 64-64 MLP gains nothing from more)",
    )
    parser.add_argument("--jobs", type=int, default=1, help="SB3 runs trained at a time, one process each")
    parser.add_argument("--out", default="results/crosscheck", help="output folder")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    args.arms = [a for a in args.arms.split(",") if a]
    args.trainers = [t for t in args.trainers.split(",") if t]
    for t in args.trainers:
        if t not in TRAINERS:
            parser.error(f"unknown trainer {t!r}; valid: {', '.join(TRAINERS)}")
    return args


def ppo_config(args: argparse.Namespace) -> ppo.PPOConfig:
    """Both trainers' PPO settings: the defaults with ``--steps`` and ``--eval-freq``."""
    overrides = {"total_timesteps": args.steps}
    if args.eval_freq is not None:
        overrides["eval_freq"] = args.eval_freq
    return ppo.PPOConfig.from_defaults(**overrides)


def _require_sb3(torch_threads: int) -> None:
    """Exit with a one-line message without the [sb3] extra; set torch's threads otherwise."""
    try:
        import stable_baselines3  # noqa: F401
        import torch
    except ImportError as err:
        sys.exit(f"crosscheck: the SB3 side needs the [sb3] extra (pip install -e '.[sb3]'): {err}")
    torch.set_num_threads(torch_threads)


def _run_aero_jax_arm(arm: str, params: EnvParams, config: ppo.PPOConfig, seeds: int, runs_dir: Path) -> Curves:
    """The aero_jax side of ``arm``: its stored runs if they match the budget, trained (and
    stored) otherwise; a stored record with fewer than ``seeds`` seeds is refused."""
    path = runs_dir / f"{arm}__aero_jax.json"
    record = _load_run(path, config.steps_per_run, config.eval_freq)
    if record is None:
        c = run_aero_jax(config, params, seeds)
        record = {
            "seeds": [
                {
                    "step": c.step.tolist(),
                    "deviation": d.tolist(),
                    "voltage": v.tolist(),
                    "crashed": k.tolist(),
                    "seconds": c.seconds / seeds,
                }
                for d, v, k in zip(c.deviation, c.voltage, c.crashed)
            ]
        }
        atomic_write_json(path, {"key": _run_key(config.steps_per_run, config.eval_freq), **record})
        _log(f"arm {arm}: aero_jax {seeds} seeds in {c.seconds:.0f} s (compile included)")
    if len(record["seeds"]) < seeds:
        raise SystemExit(
            f"crosscheck: {path} holds {len(record['seeds'])} seeds, fewer than --seeds "
            f"{seeds}; delete it to train them"
        )
    return _curves(record["seeds"][:seeds])


def train(
    args: argparse.Namespace, params: dict[str, EnvParams], config: ppo.PPOConfig, runs_dir: Path
) -> dict[str, dict[str, Curves]]:
    """``{arm: {trainer: Curves}}`` for the trainers of ``args``, every run stored in ``runs_dir``
    (and taken from there where it already is)."""
    runs_dir.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, Curves]] = {a: {} for a in params}
    if "aero_jax" in args.trainers:
        for arm in params:
            results[arm]["aero_jax"] = _run_aero_jax_arm(arm, params[arm], config, args.seeds, runs_dir)
    if "sb3" in args.trainers:
        sb3 = _run_sb3_all(
            params, config.steps_per_run, args.seeds, config.eval_freq, runs_dir, args.jobs, args.torch_threads, _log
        )
        for arm in params:
            results[arm]["sb3"] = sb3[arm]
    return results


def _z_row(arm: str, a: dict, b: dict) -> dict:
    """The z scores of :func:`summarize`'s statistics ``a`` (SB3) against ``b`` (aero_jax)."""
    z = lambda name: report.z_score(a[f"{name}_mean"], a[f"{name}_std"], b[f"{name}_mean"], b[f"{name}_std"])  # noqa: E731
    return {"arm": arm, "z_steps": z("steps_to_4"), "z_deviation": z("deviation"), "z_voltage": z("voltage")}


def tabulate(results: dict[str, dict[str, Curves]]) -> tuple[list[dict], list[dict], list[dict]]:
    """The rows of ``table.csv``, ``z.csv`` (arms with both trainers) and ``curves.csv``."""
    table, zrows, curve_rows = [], [], []
    for arm, by_trainer in results.items():
        summary = {t: summarize(c) for t, c in by_trainer.items()}
        for t, s in summary.items():
            table.append({"arm": arm, "trainer": t, **s})
            c = by_trainer[t]
            curve_rows += [
                {
                    "arm": arm,
                    "trainer": t,
                    "seed": i,
                    "step": int(step),
                    "deviation": float(c.deviation[i, j]),
                    "voltage": float(c.voltage[i, j]),
                    "crashed": bool(c.crashed[i, j]),
                }
                for i in range(c.deviation.shape[0])
                for j, step in enumerate(c.step)
            ]
        if len(summary) == 2:
            zrows.append(_z_row(arm, summary["sb3"], summary["aero_jax"]))
    return table, zrows, curve_rows


def _build_manifest(
    args: argparse.Namespace, argv, config: ppo.PPOConfig, results: dict[str, dict[str, Curves]]
) -> dict:
    """``manifest.json``: arguments, arms, PPO config, timings, versions and machine (the floor's,
    under this manifest's keys)."""
    arms = list(results)
    return {
        "command": "python -m aero_jax.crosscheck " + " ".join(sys.argv[1:] if argv is None else argv),
        "arms": {a: {"preset": _arm_spec(a).preset, "overrides": _arm_spec(a).overrides} for a in arms},
        "trainers": args.trainers,
        "steps_per_run": config.steps_per_run,
        "seeds": args.seeds,
        "eval_freq": config.eval_freq,
        "threshold_deg": THRESHOLD_DEG,
        "ppo_config": {f.name: getattr(config, f.name) for f in dataclasses.fields(config)},
        "statistics": "steps_to_4 over the runs that reach 4 deg; final = last evaluation; std ddof=0; "
        "z = (mu_sb3 - mu_aero_jax) / sqrt(s_sb3^2 + s_aero_jax^2)",
        "seconds": {a: {t: c.seconds for t, c in results[a].items()} for a in arms},
        "env_steps_per_second": {
            a: {t: args.seeds * config.steps_per_run / c.seconds for t, c in results[a].items()} for a in arms
        },
        "torch_threads": args.torch_threads,
        "jobs": args.jobs,
        "versions": provenance.package_versions(SB3_PACKAGES),
        "machine": {"platform": platform.platform(), "processor": provenance.cpu_model()},
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def write_outputs(
    out: Path,
    results: dict[str, dict[str, Curves]],
    table: list[dict],
    zrows: list[dict],
    curve_rows: list[dict],
    manifest: dict,
) -> None:
    """``table.csv``, ``z.csv``, ``curves.csv``, ``curves.png`` and ``manifest.json`` in ``out``
    (each written atomically), and the table and z scores on stdout."""
    _write_csv(out / "table.csv", TABLE_COLUMNS, table)
    _write_csv(out / "z.csv", Z_COLUMNS, zrows)
    _write_csv(out / "curves.csv", ["arm", "trainer", "seed", "step", "deviation", "voltage", "crashed"], curve_rows)
    plot_curves(results, out / "curves.png")
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=2, default=float) + "\n")
    _log(f"wrote {out}/table.csv, z.csv, curves.csv, curves.png, manifest.json")
    for row in table:
        _log("  " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
    for row in zrows:
        _log("  " + ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))


def main(argv=None) -> dict:
    """Parse, train (or take the stored runs), tabulate, write the outputs; returns the table,
    the z scores and the manifest."""
    args = parse_args(argv)
    params = {a: arm_params(a) for a in args.arms}  # validates the arm names before any training
    config = ppo_config(args)
    if "sb3" in args.trainers:
        _require_sb3(args.torch_threads)
    out = Path(args.out)
    results = train(args, params, config, out / "runs")
    table, zrows, curve_rows = tabulate(results)
    manifest = _build_manifest(args, argv, config, results)
    write_outputs(out, results, table, zrows, curve_rows, manifest)
    return {"table": table, "z": zrows, "manifest": manifest}


if __name__ == "__main__":
    main()
