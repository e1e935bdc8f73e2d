"""Running a sweep: every arm x seed in one compiled program, in resumable chunks.

The compiled core is ``ppo.ppo_iteration`` vmapped over the run axis (arms x seeds, flattened
arm-major, sharded over all devices) and scanned over ``chunk_iterations`` iterations. Between
chunks the host prints progress and writes an orbax checkpoint of the whole sweep state
(train states and metrics so far) atomically; ``resume`` restarts from it and reproduces the
uninterrupted run exactly (same keys, same compiled program).

The last chunk has the same length as the others: iterations past the end are skipped by a
``lax.cond`` on the (unbatched) iteration index, so a sweep compiles once.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from aero_jax.task import env as env_lib
from aero_jax.task import evaluation
from aero_jax.sweep import parallel
from aero_jax.learner import ppo
from aero_jax.sweep.checkpoint import Checkpointer
from aero_jax.config import ConfigError
from aero_jax.task.formulation import EVAL_PROFILE_DEG
from aero_jax.sweep.spec import SweepSpec

CHECKPOINT_DIR = "checkpoint"
N_GENERALIZATION_PROFILES = 20
GENERALIZATION_SEED = 2024
"""The fixed, seeded set of random 80 s profiles of the generalization test."""


@dataclasses.dataclass
class SweepResult:
    """Host-side results of a finished sweep; the run axis ``[R]`` is arm-major (arm, seed)."""

    spec: SweepSpec
    config: ppo.PPOConfig
    metrics: ppo.IterationMetrics  # [R, n_iterations]
    final_params: dict  # [R, ...]
    diverged_at: np.ndarray  # [R] env step, -1 if never
    final_eval: evaluation.EvalMetrics  # [R]
    final_trace: evaluation.EvalTrace  # [R, 800]
    segments: evaluation.SegmentMetrics  # [R, n_segments]
    generalization: np.ndarray  # [R, N_GENERALIZATION_PROFILES] mean deviation [deg]
    compile_s: float  # wall time of the first chunk (compilation + one chunk)
    wall_s: float  # wall time of the training loop, compilation included
    device: str

    def per_arm(self, x) -> np.ndarray:
        """Reshape a run-axis array ``[R, ...]`` to ``[n_arms, n_seeds, ...]``."""
        x = np.asarray(x)
        return x.reshape(len(self.spec.arms), self.spec.seeds, *x.shape[1:])


# --------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------


def run_keys(spec: SweepSpec) -> np.ndarray:
    """PRNG keys ``[R, 2]``: run s of every arm starts from ``PRNGKey(seed_offset + s)``, as an
    SB3 study seeds run s of each arm with seed s."""
    seeds = np.tile(np.arange(spec.seeds) + spec.seed_offset, len(spec.arms))
    return np.stack([np.asarray(jax.random.PRNGKey(int(s))) for s in seeds])


def run_env_params(spec: SweepSpec) -> env_lib.EnvParams:
    """Env params ``[R]``, arm-major."""
    return env_lib.stack([p for p in spec.env_params() for _ in range(spec.seeds)])


def _pad_runs(tree, n_padded: int):
    """Pad the run axis to ``n_padded`` by repeating the last run (its results are dropped)."""
    def pad(x):
        x = np.asarray(x)
        extra = n_padded - x.shape[0]
        return x if extra == 0 else np.concatenate([x, np.repeat(x[-1:], extra, axis=0)])
    return jax.tree.map(pad, tree)


def generalization_profiles(n: int = N_GENERALIZATION_PROFILES, seed: int = GENERALIZATION_SEED):
    """``[n, 8]`` random profiles [rad]: 8 segments of 10 s, each target uniform in +-40 deg."""
    lim = np.deg2rad(40.0)
    return jax.random.uniform(jax.random.PRNGKey(seed), (n, len(EVAL_PROFILE_DEG)), minval=-lim, maxval=lim)


# --------------------------------------------------------------------------------------
# Compiled pieces
# --------------------------------------------------------------------------------------


def make_chunk_fn(config: ppo.PPOConfig, n_chunk: int, mesh=None, per_device: bool = True):
    """``jit`` of ``(env_params [R], state [R], first_iteration) -> (state, metrics [R, n_chunk])``.

    ``first_iteration`` is not batched, so both the evaluation ``cond`` inside an iteration and
    the skip ``cond`` past the last iteration stay real branches. With a ``mesh``, inputs and
    outputs are pinned to the run sharding, so the state a chunk returns is the state the next
    chunk was compiled for (otherwise the second chunk recompiles for the output's layout).
    The program is written per device (:func:`aero_jax.sweep.parallel.per_device`); with
    ``per_device=False`` XLA's SPMD partitioner splits it instead (the benchmark's lever).
    """
    n_total = config.n_iterations

    def one_run(env_params, state, first_iteration):
        metrics_shape = jax.eval_shape(
            lambda s: ppo.ppo_iteration(config, env_params, s, first_iteration)[1], state)

        def skip(state):
            return state, jax.tree.map(lambda s: jnp.full(s.shape, -1 if s.dtype == jnp.int32 else 0, s.dtype),
                                       metrics_shape)

        def body(state, iteration):
            return jax.lax.cond(iteration < n_total,
                                lambda s: ppo.ppo_iteration(config, env_params, s, iteration), skip, state)

        return jax.lax.scan(body, state, first_iteration + jnp.arange(n_chunk, dtype=jnp.int32))

    fn = jax.vmap(one_run, in_axes=(0, 0, None))
    if mesh is None:
        return jax.jit(fn, donate_argnums=(1,))
    runs, scalar = parallel.run_sharding(mesh), parallel.replicated_sharding(mesh)
    if per_device:
        fn = parallel.per_device(fn, mesh, (True, True, False))
    return jax.jit(fn, donate_argnums=(1,), in_shardings=(runs, runs, scalar), out_shardings=(runs, runs))


def final_evaluation(env_params, params):
    """One run's final policy: the profile (metrics, trace, segment metrics) and the mean
    deviation on each random profile. Pure; vmapped over runs."""
    policy = ppo.deterministic_policy(params)
    m, trace = evaluation.evaluate(policy, env_params)
    seg = evaluation.segment_metrics(trace, env_params.plant.dt, env_lib.Formulation().profile_segment_steps)

    def on_profile(profile):
        p = env_params.replace(formulation=env_params.formulation.replace(profile=profile))
        return evaluation.evaluate(policy, p)[0].deviation_deg

    return m, trace, seg, jax.vmap(on_profile)(generalization_profiles())


# --------------------------------------------------------------------------------------
# Host side
# --------------------------------------------------------------------------------------


class Progress:
    """Progress lines on stderr: iterations and steps done, elapsed, ETA, median deviation per arm."""

    def __init__(self, spec: SweepSpec, config: ppo.PPOConfig, n_groups: int = 1, stream=None):
        self.spec, self.config = spec, config
        self.stream = stream  # None: sys.stderr at the time of printing (pytest swaps it)
        self.total = config.n_iterations * n_groups
        self.t0 = time.time()
        self.first = None  # (time, done) after the first chunk, which includes compilation

    def update(self, done: int, latest_dev: np.ndarray | None) -> None:
        now = time.time()
        if self.first is None:
            self.first, eta = (now, done), "after the first chunk"
        else:
            rate = (done - self.first[1]) / max(now - self.first[0], 1e-9)
            eta = _hms((self.total - done) / rate) if rate > 0 else "?"
        line = (f"[{self.spec.name}] iteration {done}/{self.total} "
                f"({100.0 * done / self.total:.0f}%, {done * self.config.n_steps:,} steps per run) | "
                f"elapsed {_hms(now - self.t0)} | ETA {eta}")
        if latest_dev is not None and np.isfinite(latest_dev).any():
            med = [np.nanmedian(d) if np.isfinite(d).any() else np.nan for d in latest_dev]
            line += "\n    median deviation [deg]: " + ", ".join(
                f"{a.name} {m:.2f}" for a, m in zip(self.spec.arms, med))
        print(line, file=self.stream or sys.stderr, flush=True)


def _hms(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600:d}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def prepare_out_dir(out: Path, resume: bool, force: bool) -> None:
    """Refuse an existing, non-empty output directory unless ``resume`` or ``force``."""
    if out.exists() and any(out.iterdir()):
        if resume:
            return
        if not force:
            finished = (out / "manifest.json").is_file() and not (out / CHECKPOINT_DIR).exists()
            what = "holds a finished sweep (results/ ships with the committed study)" if finished else "exists"
            raise ConfigError(f"{out}: output directory {what}; pass --force to overwrite it, --out DIR to "
                              f"write elsewhere, or --resume to continue an interrupted run")
        shutil.rmtree(out)
    elif resume:
        raise ConfigError(f"{out}: nothing to resume (no output directory or it is empty)")
    out.mkdir(parents=True, exist_ok=True)


def _unset(x: np.ndarray) -> np.ndarray:
    """A metrics buffer before its iteration ran: -1 for steps, False for flags, else NaN."""
    value = -1 if x.dtype == np.int32 else (False if x.dtype == bool else np.nan)
    return np.full(x.shape, value, x.dtype)


def _checkpoint_like(config, env0, keys0, n_rows: int, init_fn):
    """Zeros with the structure and shapes of a checkpoint, to restore into."""
    state = jax.eval_shape(init_fn, config, env0, keys0)
    m = jax.eval_shape(lambda e, s: jax.vmap(
        lambda e1, s1: ppo.ppo_iteration(config, e1, s1, jnp.int32(0))[1])(e, s), env0, state)
    zeros = lambda s, lead: np.zeros(lead + tuple(s.shape[1:]), s.dtype)
    return {
        "state": jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), state),
        "metrics": jax.tree.map(lambda s: zeros(s, (n_rows, config.n_iterations)), m),
        "final_params": jax.tree.map(lambda s: zeros(s, (n_rows,)), state.params),
    }


def _latest_eval(metrics, n_runs: int, n_arms: int, done: int):
    """``[n_arms, n_seeds]`` deviation of each run's latest evaluation so far (NaN if none)."""
    dev = np.asarray(metrics.eval_deviation)[:n_runs, :done]
    has = np.asarray(metrics.eval_step)[:n_runs, :done] >= 0
    if not has.any():
        return None
    last = done - 1 - np.argmax(has[:, ::-1], axis=1)
    latest = np.where(has.any(axis=1), dev[np.arange(n_runs), last], np.nan)
    return latest.reshape(n_arms, -1)


def diverged_at(metrics: ppo.IterationMetrics, config: ppo.PPOConfig) -> np.ndarray:
    """First env step (end of its iteration) at which a run turned non-finite, -1 if never."""
    bad = ~np.asarray(metrics.finite, bool)
    first = np.where(bad.any(axis=1), bad.argmax(axis=1), -1)
    return np.where(first >= 0, (first + 1) * config.n_steps, -1)


def describe_devices() -> str:
    devs = jax.devices()
    kinds = "/".join(sorted({d.device_kind for d in devs}))
    return f"{len(devs)} x {kinds} ({jax.default_backend()}), {jax.process_count()} process(es)"


def run_sweep(spec: SweepSpec, out, resume: bool = False, max_parallel: int | None = None,
              stop_after_chunks: int | None = None, progress: Progress | None = None):
    """Train every run of ``spec``, checkpointing into ``out/checkpoint`` after every chunk.

    ``max_parallel`` bounds the runs trained at once; more runs go in successive groups.
    Returns a :class:`SweepResult`, or None when stopped by ``stop_after_chunks`` (this is
    how the tests interrupt a sweep).
    """
    out = Path(out)
    config = spec.ppo_config()
    mesh = parallel.run_mesh()
    n_arms, n_runs = len(spec.arms), len(spec.arms) * spec.seeds
    group = parallel.padded_size(min(max_parallel or n_runs, n_runs), mesh)
    n_groups = math.ceil(n_runs / group)
    n_rows = n_groups * group
    n_total = config.n_iterations
    n_chunk = min(spec.chunk_iterations, n_total)
    n_chunks = math.ceil(n_total / n_chunk)

    all_env = _pad_runs(run_env_params(spec), n_rows)
    all_keys = _pad_runs(run_keys(spec), n_rows)
    init_fn = jax.jit(jax.vmap(ppo.init_train_state, in_axes=(None, 0, 0)),
                      out_shardings=parallel.run_sharding(mesh))
    chunk_fn = make_chunk_fn(config, n_chunk, mesh)
    ckpt = Checkpointer(out / CHECKPOINT_DIR)
    progress = progress or Progress(spec, config, n_groups)
    config_hash = spec.config_hash()

    env_of = lambda g: jax.tree.map(lambda x: x[g * group:(g + 1) * group], all_env)
    start_group, start_chunk, state = 0, 0, None
    like = _checkpoint_like(config, env_of(0), all_keys[:group], n_rows, init_fn)
    metrics = jax.tree.map(_unset, like["metrics"])
    final_params = like["final_params"]
    if resume and ckpt.latest() is not None:
        meta = ckpt.latest()
        if meta.get("config_hash") != config_hash:
            raise ConfigError(f"{out}: the checkpoint belongs to another sweep configuration (hash "
                              f"{meta.get('config_hash')}, this one {config_hash}); use --force to restart")
        tree, meta = ckpt.restore(like)
        start_group, start_chunk = meta["group"], meta["chunk"]
        metrics, final_params, state = tree["metrics"], tree["final_params"], tree["state"]
        print(f"[{spec.name}] resuming at group {start_group + 1}/{n_groups}, iteration "
              f"{start_chunk * n_chunk}/{n_total}", file=sys.stderr)

    t_start = time.time()
    compile_s = None
    for g in range(start_group, n_groups):
        rows = slice(g * group, (g + 1) * group)
        env_g = parallel.shard_runs(env_of(g), mesh)
        if g == start_group and state is not None:
            state, first_chunk = parallel.shard_runs(state, mesh), start_chunk
        else:
            state, first_chunk = init_fn(config, env_g, parallel.shard_runs(all_keys[rows], mesh)), 0
        for c in range(first_chunk, n_chunks):
            t0 = time.time()
            state, m = chunk_fn(env_g, state, jnp.int32(c * n_chunk))
            m = parallel.to_host(m)
            compile_s = compile_s if compile_s is not None else time.time() - t0
            lo, hi = c * n_chunk, min((c + 1) * n_chunk, n_total)
            for dst, src in zip(jax.tree.leaves(metrics), jax.tree.leaves(m)):
                dst[rows, lo:hi] = src[:, : hi - lo]
            group_done = c + 1 == n_chunks
            host_state = parallel.to_host(state)
            if group_done:
                for dst, src in zip(jax.tree.leaves(final_params), jax.tree.leaves(host_state.params)):
                    dst[rows] = src
            if parallel.is_main_process() and not (group_done and g == n_groups - 1):
                nxt = (g + 1, 0) if group_done else (g, c + 1)
                ckpt.save(g * n_chunks + c + 1,
                          {"state": host_state, "metrics": metrics, "final_params": final_params},
                          {"group": nxt[0], "chunk": nxt[1], "config_hash": config_hash, "sweep": spec.name})
            progress.update(g * n_total + hi, _latest_eval(metrics, n_runs, n_arms, hi))
            if stop_after_chunks is not None:
                stop_after_chunks -= 1
                if stop_after_chunks == 0:
                    return None
        state = None
    wall = time.time() - t_start

    take = lambda tree: jax.tree.map(lambda x: np.asarray(x)[:n_runs], tree)
    metrics, final_params = take(metrics), take(final_params)
    ev, trace, seg, gen = parallel.to_host(jax.jit(jax.vmap(final_evaluation))(take(all_env), final_params))
    return SweepResult(
        spec=spec, config=config, metrics=metrics, final_params=final_params,
        diverged_at=diverged_at(metrics, config), final_eval=ev, final_trace=trace, segments=seg,
        generalization=np.asarray(gen), compile_s=compile_s or 0.0, wall_s=wall, device=describe_devices(),
    )
