"""Running a sweep: every arm x seed in one compiled program, in resumable chunks.

The compiled core is ``ppo.ppo_iteration`` vmapped over the run axis (arms x seeds, flattened
arm-major, sharded over all devices) and scanned over ``chunk_iterations`` iterations. Between
chunks the host prints progress and writes an orbax checkpoint of the whole sweep state
(train states and metrics so far) atomically; ``resume`` restarts from it and reproduces the
uninterrupted run exactly (same keys, same compiled program).

The last chunk has the same length as the others: iterations past the end are skipped by a
``lax.cond`` on the (unbatched) iteration index, so a sweep compiles once.

Several processes (``jax.distributed``, :mod:`aero_jax.sweep.parallel`) run this same loop in
lockstep over one global mesh: each trains its devices' share of the runs, the sharded state
and metrics are all-gathered to every process after a chunk, and every process takes part in
each orbax save of that (identical) host tree, as orbax's multi-process protocol requires
(:func:`save_checkpoint`); process 0 alone writes files. The final evaluation runs in full on
every process from host arrays, so nothing of it is gathered. The numbers are those of one
process with the same total device count, bit for bit (``tests/test_distributed.py``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from aero_jax.config import ConfigError, count, hms
from aero_jax.learner import ppo
from aero_jax.store import checkpointer
from aero_jax.store.checkpointer import Checkpointer
from aero_jax.sweep import out_dir, parallel
from aero_jax.sweep.live_log import LiveLog
from aero_jax.sweep.spec import ResolvedSweep
from aero_jax.task import env as env_lib
from aero_jax.task import evaluation
from aero_jax.task.formulation import EVAL_PROFILE_DEG

CHECKPOINT_DIR = "checkpoint"
LOCK_FILE = ".lock"  # aero_jax.sweep.lock.OutputLock's file
N_GENERALIZATION_PROFILES = 20
GENERALIZATION_SEED = 2024
"""The fixed, seeded set of random 80 s profiles of the generalization test."""


@dataclasses.dataclass
class SweepResult:
    """Host-side results of a finished sweep; the run axis ``[R]`` is arm-major (arm, seed)."""

    spec: ResolvedSweep
    config: ppo.PPOConfig
    metrics: ppo.IterationMetrics  # [R, n_iterations]
    final_params: dict  # [R, ...]
    diverged_at: np.ndarray  # [R] env step, -1 if never
    final_eval: evaluation.EvalMetrics  # [R]
    final_trace: evaluation.EvalTrace  # [R, 800]
    segments: evaluation.SegmentMetrics  # [R, n_segments]
    generalization: np.ndarray  # [R, N_GENERALIZATION_PROFILES] mean deviation [deg]
    compile_s: float  # wall time of compiling the chunk program [s] (0 when nothing was trained)
    wall_s: float  # wall time of the training loop, compilation included
    device: str
    chunk_s: list = dataclasses.field(default_factory=list)  # wall time per chunk [s], every session's
    layout: dict = dataclasses.field(default_factory=dict)  # devices and runs at once

    def per_arm(self, x) -> np.ndarray:
        """Reshape a run-axis array ``[R, ...]`` to ``[n_arms, n_seeds, ...]``."""
        x = np.asarray(x)
        return x.reshape(len(self.spec.arms), self.spec.seeds, *x.shape[1:])


# --------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------


def run_keys(spec: ResolvedSweep) -> np.ndarray:
    """PRNG keys ``[R, 2]``: run s of every arm starts from ``PRNGKey(seed_offset + s)``, as an
    SB3 study seeds run s of each arm with seed s."""
    seeds = np.tile(np.arange(spec.seeds) + spec.spec.seed_offset, len(spec.arms))
    return np.stack([np.asarray(jax.random.PRNGKey(int(s))) for s in seeds])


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
    """``jit`` of ``(env_params [R], state [R], first_iteration, ppo_runs) -> (state, metrics
    [R, n_chunk])``; ``ppo_runs`` is ``{traced PPO field: [R]}`` (:attr:`ResolvedSweep.per_run_ppo`,
    often empty): each run trains with ``config`` and its own values of those fields.

    ``first_iteration`` is an int32 scalar, or ``[first, stop]`` (int32 ``[2]``, the runner's
    form): iterations from ``stop`` on are skipped as those past the last one are, so one
    compiled program also runs a chunk's first iteration alone (:func:`_train_group`'s first
    progress line) and then the rest of that chunk, with the numbers of the whole chunk.
    It is not batched, so both the evaluation ``cond`` inside an iteration and
    the skip ``cond`` past the last iteration stay real branches. With a ``mesh``, inputs and
    outputs are pinned to the run sharding, so the state a chunk returns is the state the next
    chunk was compiled for (otherwise the second chunk recompiles for the output's layout).
    The program is written per device (:func:`aero_jax.sweep.parallel.per_device`); with
    ``per_device=False`` XLA's SPMD partitioner splits it instead (the benchmark's lever).
    """
    n_total = config.n_iterations

    def one_run(env_params, state, first_iteration, ppo_run):
        config_run = config.replace(**ppo_run)
        if first_iteration.ndim == 0:
            first, stop = first_iteration, n_total
        else:
            first, stop = first_iteration[0], jnp.minimum(first_iteration[1], n_total)
        metrics_shape = jax.eval_shape(lambda s: ppo.ppo_iteration(config_run, env_params, s, first)[1], state)

        def skip(state):
            return state, jax.tree.map(
                lambda s: jnp.full(s.shape, -1 if s.dtype == jnp.int32 else 0, s.dtype), metrics_shape
            )

        def body(state, iteration):
            return jax.lax.cond(
                iteration < stop, lambda s: ppo.ppo_iteration(config_run, env_params, s, iteration), skip, state
            )

        return jax.lax.scan(body, state, first + jnp.arange(n_chunk, dtype=jnp.int32))

    fn = jax.vmap(one_run, in_axes=(0, 0, None, 0))
    if mesh is None:
        return jax.jit(fn, donate_argnums=(1,))
    runs, scalar = parallel.run_sharding(mesh), parallel.replicated_sharding(mesh)
    if per_device:
        fn = parallel.per_device(fn, mesh, (True, True, False, True))
    return jax.jit(fn, donate_argnums=(1,), in_shardings=(runs, runs, scalar, runs), out_shardings=(runs, runs))


def make_init_fn(config: ppo.PPOConfig, mesh):
    """``jit`` of ``(env_params [R], keys [R], ppo_runs) -> TrainState [R]`` (SB3's init, with
    each run's own ``log_std_init`` where ``ppo_runs`` sets it)."""

    def one_run(env_params, key, ppo_run):
        return ppo.init_train_state(config.replace(**ppo_run), env_params, key)

    return jax.jit(jax.vmap(one_run), out_shardings=parallel.run_sharding(mesh))


def _final_evaluation(env_params, params):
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

    def __init__(self, spec: ResolvedSweep, config: ppo.PPOConfig, n_groups: int = 1, stream=None):
        self.spec, self.config = spec, config
        self.stream = stream  # None: sys.stderr at the time of printing (pytest swaps it)
        self.total = config.n_iterations * n_groups
        self.t0 = time.time()
        self.start = None  # (time, done) when this session's training began (after compilation)

    def started(self, done: int) -> None:
        """Training (not compilation) begins now, ``done`` iterations in."""
        self.start = (time.time(), done)

    def compiled(self, seconds: float, runs_at_once: int, chunk: int = 1) -> None:
        then = (
            f"a first line after one iteration; the checkpoint, progress.csv and tb/ after the first chunk "
            f"({count(chunk, 'iteration')})"
            if chunk > 1
            else "the checkpoint and the logs after each iteration"
        )
        print(
            f"[{self.spec.name}] compiled the training program in {seconds:.0f} s ({count(runs_at_once, 'run')} "
            f"at once); {then}",
            file=self.stream or sys.stderr,
            flush=True,
        )

    def update(self, done: int, latest_dev: np.ndarray | None, first_iteration: bool = False) -> None:
        """A progress line at ``done`` iterations (of all groups); ``first_iteration``: the early
        line after the session's first iteration, before its chunk's checkpoint."""
        now = time.time()
        if self.start is None:
            self.start = (self.t0, 0)
        rate = (done - self.start[1]) / max(now - self.start[0], 1e-9)
        eta = hms((self.total - done) / rate) if rate > 0 else "?"
        line = (
            f"[{self.spec.name}] iteration {done}/{self.total} "
            f"({100.0 * done / self.total:.0f}%, {done * self.config.n_steps:,} steps per run) | "
            f"elapsed {hms(now - self.t0)} | ETA {eta}"
        )
        if first_iteration:
            line += " (from the first iteration; the logs follow the first chunk)"
        if latest_dev is not None and np.isfinite(latest_dev).any():
            med = [np.nanmedian(d) if np.isfinite(d).any() else np.nan for d in latest_dev]
            line += "\n    median deviation [deg]: " + ", ".join(
                f"{a.name} {m:.2f}" for a, m in zip(self.spec.arms, med)
            )
        print(line, file=self.stream or sys.stderr, flush=True)


OUTPUTS = (
    "metrics.npz",
    "table.csv",
    "table.md",
    "table.tex",
    "curves.png",
    "eval_trace.png",
    "policies.json",
    "policies",
    "manifest.json",
)
"""What a finished sweep holds (``manifest.json`` is written last)."""
WRITTEN = frozenset({*OUTPUTS, CHECKPOINT_DIR, LOCK_FILE, "policies.tmp", "progress.csv", "tb", "live"})
"""Every name a sweep writes in its output directory: ``--force`` deletes these and nothing else."""
_TEMP_NAME = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")  # store.files' temporary files


def prepare_out_dir(out: Path, resume: bool, force: bool) -> str:
    """Make ``out`` ready; returns ``"fresh"``, ``"resume"`` or ``"complete"``.

    A directory holding anything a sweep does not write is refused whatever the flags (``--force``
    must only ever delete what a sweep wrote). A sweep's directory is refused unless ``resume``
    (continue; or, when finished, rewrite what is missing from the final checkpoint, which a
    finished sweep keeps) or ``force`` (the sweep's files are deleted, the lock of this run kept).
    """
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    entries = [p for p in out.iterdir() if p.name != LOCK_FILE] if out.exists() else []
    foreign = out_dir.foreign(out)  # file by file, below the top level too (#37 item 5)
    if foreign:
        raise ConfigError(out_dir.describe_foreign(out, foreign))
    complete = (out / "manifest.json").is_file()
    if entries and force:
        for p in entries:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        entries = []
    if entries:
        if resume:
            missing = [name for name in OUTPUTS if not (out / name).exists()]
            if complete and not missing:
                return "complete"
            if not (out / CHECKPOINT_DIR / "latest.json").is_file() and complete:
                raise ConfigError(
                    f"--out {out}: a finished sweep without {', '.join(missing)} and without the "
                    f"final checkpoint to rewrite them from; --force to train it again"
                )
            return "resume"
        what = "holds a finished sweep" if complete else "holds an interrupted sweep"
        raise ConfigError(
            f"--out {out}: the directory {what}; pass --resume to continue it (or rewrite what is "
            f"missing), --force to delete it and start again, or --out DIR to write elsewhere"
        )
    if resume:
        raise ConfigError(f"--out {out}: nothing to resume (no output directory or it is empty); drop --resume")
    out.mkdir(parents=True, exist_ok=True)
    return "fresh"


def check_finished(sweep: ResolvedSweep, out: Path, layout: dict) -> None:
    """Refuse a finished output of other settings than ``sweep`` on ``layout`` (its manifest's
    configuration hash differs), naming what differs."""
    manifest = json.loads((out / "manifest.json").read_text())
    if manifest.get("config_hash") != sweep.config_hash(layout):
        diff = _describe_difference(manifest.get("hash_parts"), sweep.hash_parts_with(layout))
        raise ConfigError(
            f"--out {out}: holds a finished sweep of other settings ({diff}); --out DIR to write "
            f"elsewhere, or --force to replace it"
        )


def _unset(x: np.ndarray) -> np.ndarray:
    """A metrics buffer before its iteration ran: -1 for steps, False for flags, else NaN."""
    value = -1 if x.dtype == np.int32 else (False if x.dtype == bool else np.nan)
    return np.full(x.shape, value, x.dtype)


def _checkpoint_like(config, env0, keys0, ppo0, n_rows: int, init_fn):
    """Zeros with the structure and shapes of a checkpoint, to restore into."""
    state = jax.eval_shape(init_fn, env0, keys0, ppo0)
    m = jax.eval_shape(
        lambda e, s: jax.vmap(lambda e1, s1: ppo.ppo_iteration(config, e1, s1, jnp.int32(0))[1])(e, s), env0, state
    )
    zeros = lambda s, lead: np.zeros(lead + tuple(s.shape[1:]), s.dtype)
    return {
        "state": jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), state),
        "metrics": jax.tree.map(lambda s: zeros(s, (n_rows, config.n_iterations)), m),
        "final_params": jax.tree.map(lambda s: zeros(s, (n_rows,)), state.params),
    }


CHECKPOINT_LAYOUT = 2
"""The layout of the sweep's checkpoint tree, recorded as its metadata's ``tree_layout``. 1 (no
``tree_layout``): before SB3's episode window (``state.episodes``) and logged values
(``metrics.`` :data:`aero_jax.learner.ppo.LOGGED_FIELDS`); 2: with them."""
_ABSENT_BEFORE = {1: ("state.episodes", *(f"metrics.{name}" for name in ppo.LOGGED_FIELDS))}
"""The paths of today's tree that a checkpoint of each older layout lacks."""


def _layout(meta: dict) -> int:
    return int(meta.get("tree_layout", 1))


def _like_of_layout(like: dict, meta: dict):
    """What a step of ``meta``'s layout restores into (today's ``like`` without what it lacks)."""
    layout = _layout(meta)
    return like if layout >= CHECKPOINT_LAYOUT else checkpointer.without_paths(like, _ABSENT_BEFORE[layout])


def _complete(tree, like: dict, meta: dict) -> dict:
    """A restored tree of an older layout in today's: the episode window of every run empty, its
    episode in progress left out (it began before the window existed), the logged values of the
    iterations trained before unset (NaN); everything else as restored."""
    if _layout(meta) >= CHECKPOINT_LAYOUT:
        return tree
    state = like["state"]
    n = np.asarray(state.diverged_at).shape[0]
    empty = jax.tree.map(lambda x: np.repeat(np.asarray(x)[None], n, axis=0), ppo.empty_episode_window(tracked=False))
    defaults = {**like, "state": state.replace(episodes=empty), "metrics": jax.tree.map(_unset, like["metrics"])}
    return checkpointer.fill_paths(tree, defaults)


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


def _describe_difference(old: dict | None, new: dict) -> str:
    """What differs between a checkpoint's hashed settings and this run's, in words."""
    if not isinstance(old, dict):
        return "the checkpoint does not record its settings"
    diffs = _leaf_differences(old, json.loads(json.dumps(new, default=str)), ())
    text = "; ".join(diffs[:6]) + (f"; and {len(diffs) - 6} more" if len(diffs) > 6 else "")
    return text or "the settings hash differs"


def _leaf_differences(a, b, path: tuple) -> list[str]:
    """``dotted.path: old -> new`` of every leaf that differs (a changed preset names its field,
    not both environments: #37 item 10)."""
    if a == b:
        return []
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b), key=str) for d in _leaf_differences(a.get(k), b.get(k), (*path, k))]
    return [f"{'.'.join(map(str, path))}: {a!r} -> {b!r}"]


def describe_devices() -> str:
    devs = jax.devices()
    kinds = "/".join(sorted({d.device_kind for d in devs}))
    return f"{len(devs)} x {kinds} ({jax.default_backend()}), {count(jax.process_count(), 'process', 'processes')}"


def save_checkpoint(ckpt: Checkpointer, step: int, tree, meta: dict) -> None:
    """``ckpt.save(step, tree, meta)``, on one process or on all of several.

    With several processes, orbax's ``StandardCheckpointer`` is collective: every process must
    call ``save`` on the same path with the same tree (it synchronises them with barriers, and
    for numpy leaves only process 0 writes bytes; the others write nothing). A save by process
    0 alone waits in orbax's first barrier until it times out, while the others wait in the
    next chunk's gather. So process 0 runs :meth:`Checkpointer.save` (orbax, then the checksum
    manifest, ``latest.json`` and pruning, all file work of process 0 only: two processes
    hashing one step directory would read each other's temporary files), and every other
    process makes the same orbax call on the same path (``writer=False``; a filesystem all
    processes share, as orbax assumes). A barrier then holds every process until process 0 has committed the step, so
    a stop after this chunk (or a kill of all processes) leaves ``latest.json`` on this step.
    """
    if parallel.process_count() == 1:
        ckpt.save(step, tree, meta)
        return
    # Process 0 removes any leftover of this step before orbax's first barrier, which the
    # others pass only after it.
    ckpt.save(step, tree, meta, writer=parallel.is_main_process())
    parallel.barrier(f"aero_jax checkpoint {ckpt.directory.resolve()} step {step}")


def _agree_on_resume(out: Path, ckpt: Checkpointer, resume: bool, config_hash: str, fallback: bool = False):
    """Whether to resume, decided by every process alike; the checkpoint's metadata or None.

    Several processes must make the same choice (or their collectives diverge and they hang),
    so each reports what it sees of ``out`` and all stop with the same error when any differs:
    that happens when ``out`` is not on a filesystem every process shares.
    """
    meta = ckpt.latest(fallback=fallback) if resume else None
    if parallel.process_count() == 1:
        return meta
    sees_out = parallel.is_main_process() or (out / LOCK_FILE).is_file()
    code = 0 if not sees_out else (1 if meta is None else 2 + (meta.get("config_hash") == config_hash))
    codes = parallel.gather_codes(code)
    if len(set(codes)) > 1:
        first = next(i for i, c in enumerate(codes) if c != codes[0])
        what = {
            0: "does not see the output directory (no lock file of process 0 in it)",
            1: "sees no checkpoint",
            2: "sees a checkpoint of other settings",
            3: "sees the checkpoint",
        }
        raise ConfigError(
            f"{out}: process 0 {what[codes[0]]}, process {first} "
            f"{what[codes[first]]}; every process must see the same --out directory (a "
            f"filesystem shared by every host)"
        )
    return meta


@dataclasses.dataclass(frozen=True)
class Plan:
    """How a sweep's runs are laid out: ``group`` runs train at once (a multiple of the device
    count), in ``n_groups`` successive groups of ``n_chunks`` compiled chunks of ``n_chunk``
    iterations. ``layout`` is what of it changes the numbers (float summation order), recorded
    in the configuration hash."""

    n_runs: int
    group: int
    n_groups: int
    n_chunk: int
    n_chunks: int
    n_iterations: int
    layout: dict

    @property
    def n_rows(self) -> int:
        """The run axis padded to whole groups."""
        return self.n_groups * self.group


_METRIC_BYTES_PER_ITERATION = 4 * len(dataclasses.fields(ppo.IterationMetrics))
_HOST_COPIES = 3  # the buffers, the checkpoint's host copy, orbax's serialisation


def memory_refusal(where, total_timesteps: int, n_rows: int, n_iterations: int) -> str | None:
    """The one-line refusal of a sweep (the file ``where``) whose per-iteration metrics alone
    would not fit in half this machine's memory (``total_timesteps = 10**15`` asked for
    terabytes), or None. Arithmetic only: ``--layout auto`` asks it before calibrating, before
    this process's JAX backend starts."""
    need = _HOST_COPIES * n_rows * n_iterations * _METRIC_BYTES_PER_ITERATION
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None
    if need <= have / 2:
        return None
    return (
        f"{where}: {n_rows} runs x {n_iterations:,} iterations "
        f"(total_timesteps {total_timesteps:,}) need about {need / 2**30:,.1f} GiB for "
        f"their metrics alone; this machine has {have / 2**30:.1f} GiB: fewer steps or runs"
    )


def check_host_memory(sweep: ResolvedSweep, n_rows: int, n_iterations: int) -> None:
    """:func:`memory_refusal` of a resolved sweep, raised as a ``ConfigError``, before anything
    is allocated."""
    refusal = memory_refusal(sweep.spec.path, sweep.spec.total_timesteps, n_rows, n_iterations)
    if refusal is not None:
        raise ConfigError(refusal)


def plan(sweep: ResolvedSweep, mesh, max_parallel: int | None = None, program: str = "per-device") -> Plan:
    """The layout of ``sweep`` on ``mesh``; ``max_parallel`` bounds the runs trained at once
    (default :func:`aero_jax.sweep.parallel.default_runs_at_once`); ``program`` is
    ``per-device`` or ``partitioner`` (:mod:`aero_jax.sweep.layout`; recorded only when not the
    default, so that the hash of a study trained before it stays)."""
    n_runs = sweep.n_runs
    if max_parallel is None:
        accelerator = mesh.devices.flat[0].platform != "cpu"
        memory_cap = parallel.memory_runs_cap(
            parallel.machine_memory_bytes(accelerator),
            parallel.run_bytes(sweep.config.n_steps),
            mesh.devices.size,
            accelerator,
        )
        if memory_cap is not None and not accelerator:
            memory_cap *= jax.process_count()  # each process has its own host memory
        max_parallel = parallel.default_runs_at_once(
            n_runs, processes=jax.process_count(), accelerator=accelerator, memory_cap=memory_cap
        )
    group = parallel.padded_size(min(max_parallel, n_runs), mesh)
    n_total = sweep.config.n_iterations
    n_chunk = min(sweep.spec.chunk_iterations, n_total)
    check_host_memory(sweep, math.ceil(n_runs / group) * group, n_total)
    return Plan(
        n_runs=n_runs,
        group=group,
        n_groups=math.ceil(n_runs / group),
        n_chunk=n_chunk,
        n_chunks=math.ceil(n_total / n_chunk),
        n_iterations=n_total,
        layout={
            "devices": int(mesh.devices.size),
            "runs_at_once": int(group),
            **({"program": program} if program != "per-device" else {}),
        },
    )


@dataclasses.dataclass
class _Inputs:
    """The padded host inputs of every run ``[n_rows, ...]`` and the compiled programs."""

    env: env_lib.EnvParams
    keys: np.ndarray
    ppo_runs: dict
    init_fn: object
    chunk_fn: object
    compiled: object = None  # chunk_fn compiled for the group shapes (on the first group trained)

    def rows(self, p: Plan, g: int, tree):
        return jax.tree.map(lambda x: x[g * p.group : (g + 1) * p.group], tree)


@dataclasses.dataclass
class _Progress:
    """Where training stands: the next (group, chunk), the host metrics and final parameters of
    every row, the restored device state of the group in progress (None: start it fresh)."""

    group: int
    chunk: int
    metrics: ppo.IterationMetrics
    final_params: dict
    state: object = None
    chunk_s: list = dataclasses.field(default_factory=list)  # wall time of every chunk so far [s], all sessions


def _restore_or_init(
    sweep: ResolvedSweep, p: Plan, inputs: _Inputs, ckpt: Checkpointer, out: Path, resume: bool, fallback: bool = False
) -> _Progress:
    """The training so far: from the checkpoint when resuming one of these settings (refused
    with the difference named when its settings differ), else empty buffers."""
    like = _checkpoint_like(
        sweep.config,
        inputs.rows(p, 0, inputs.env),
        inputs.keys[: p.group],
        inputs.rows(p, 0, inputs.ppo_runs),
        p.n_rows,
        inputs.init_fn,
    )
    config_hash = sweep.config_hash(p.layout)
    meta = _agree_on_resume(out, ckpt, resume, config_hash, fallback)
    if meta is None:
        if resume and parallel.is_main_process():
            print(f"[{sweep.name}] {out / CHECKPOINT_DIR}: no checkpoint yet; training from the start", file=sys.stderr)
        return _Progress(0, 0, jax.tree.map(_unset, like["metrics"]), like["final_params"])
    if meta.get("config_hash") != config_hash:
        raise ConfigError(
            f"{out}: the checkpoint was made with another configuration "
            f"({_describe_difference(meta.get('hash_parts'), sweep.hash_parts_with(p.layout))}); "
            f"rerun with the same settings, or pass --force to start again"
        )
    tree, meta = ckpt.restore(lambda m: _like_of_layout(like, m), fallback=fallback)
    tree = _complete(tree, like, meta)
    chunk_s = [float(x) for x in meta.get("chunk_wall_s", [])]
    if parallel.is_main_process():
        if meta["group"] >= p.n_groups:
            print(
                f"[{sweep.name}] the checkpoint holds the finished training; writing the outputs from it",
                file=sys.stderr,
            )
        else:
            print(
                f"[{sweep.name}] resuming at group {meta['group'] + 1}/{p.n_groups}, iteration "
                f"{meta['chunk'] * p.n_chunk}/{p.n_iterations}",
                file=sys.stderr,
            )
    # At a group boundary (chunk 0) the saved state is the previous group's: the next group starts fresh.
    state = tree["state"] if meta["chunk"] > 0 else None
    return _Progress(meta["group"], meta["chunk"], tree["metrics"], tree["final_params"], state, chunk_s)


@dataclasses.dataclass(frozen=True)
class ChunkDone:
    """What the runner's callbacks see after each chunk (brax's ``progress_fn``, rejax's
    ``eval_callback``, on the host between compiled chunks; nothing of it enters the program).

    ``metrics`` are the host buffers of every row ``[n_rows, n_iterations]``, filled for the rows
    ``runs`` (the group's real runs, padding left out) up to iteration ``hi``; iterations ``[lo,
    hi)`` of those runs were just trained, in ``chunk_s`` seconds. ``done`` counts the iterations of
    all groups so far, out of ``total``. ``checkpointed``: the chunk's checkpoint is committed
    (False only for the first iteration of a session's first chunk, run alone for a first progress
    line within seconds of the compile; the rest of that chunk follows, then its checkpoint).
    ``params`` are the group's policy parameters after the chunk (host, rows ``[group, ...]``).
    """

    sweep: ResolvedSweep
    group: int
    chunk: int
    runs: range
    lo: int
    hi: int
    metrics: ppo.IterationMetrics
    chunk_s: float
    done: int
    total: int
    checkpointed: bool
    params: dict


def _progress_callback(progress: Progress, n_runs: int):
    """The progress lines as a callback: one after every chunk (and the early one)."""

    def on_chunk(event: ChunkDone) -> None:
        if parallel.is_main_process():
            progress.update(
                event.done,
                _latest_eval(event.metrics, n_runs, len(event.sweep.arms), event.hi),
                first_iteration=not event.checkpointed,
            )

    return on_chunk


def live_log_callback(log: LiveLog):
    """The live logs as a callback: the rows of every checkpointed chunk (the logs are derived
    from the checkpoint, so the early first iteration is not logged)."""

    def on_chunk(event: ChunkDone) -> None:
        if event.checkpointed:
            log.append(event.metrics, event.runs, event.lo, event.hi, event.chunk_s)

    return on_chunk


def stop_after(n_chunks: int):
    """A callback that stops training after ``n_chunks`` checkpointed chunks (the tests' hook,
    ``AERO_JAX_STOP_AFTER_CHUNKS``)."""
    left = [n_chunks]

    def on_chunk(event: ChunkDone) -> bool:
        if not event.checkpointed:
            return False
        left[0] -= 1
        return left[0] == 0  # as before the seam: a count of 0 never stops (tune passes what is left)

    return on_chunk


def _train_group(
    sweep: ResolvedSweep,
    p: Plan,
    inputs: _Inputs,
    mesh,
    g: int,
    done: _Progress,
    ckpt: Checkpointer,
    progress: Progress,
    callbacks,
) -> bool:
    """Train group ``g`` from ``done``'s chunk to its end, writing into ``done``'s host buffers
    and checkpointing after every chunk (the last one too: if anything fails after training, a
    full disk or a plot, ``--resume`` rewrites every output from it without training again),
    then calling each of ``callbacks`` with a :class:`ChunkDone`. Returns True when a callback
    asked to stop."""
    rows = slice(g * p.group, (g + 1) * p.group)
    env_g = parallel.shard_runs(inputs.rows(p, g, inputs.env), mesh)
    ppo_g = parallel.shard_runs(inputs.rows(p, g, inputs.ppo_runs), mesh)
    if done.state is not None:
        state, first_chunk = parallel.shard_runs(done.state, mesh), done.chunk
    else:
        state, first_chunk = inputs.init_fn(env_g, parallel.shard_runs(inputs.keys[rows], mesh), ppo_g), 0
    config_hash = sweep.config_hash(p.layout)
    first_of_session = inputs.compiled is None
    if first_of_session:  # timed apart from training, so the first chunk gives the ETA
        t0 = time.time()
        inputs.compiled = inputs.chunk_fn.lower(env_g, state, _span(0, p.n_iterations), ppo_g).compile()
        if parallel.is_main_process():
            progress.compiled(time.time() - t0, p.group, p.n_chunk)
        progress.started(g * p.n_iterations + first_chunk * p.n_chunk)
    runs = range(g * p.group, min((g + 1) * p.group, p.n_runs))

    def event(c, lo, hi, seconds, checkpointed, host_state):
        return ChunkDone(
            sweep=sweep,
            group=g,
            chunk=c,
            runs=runs,
            lo=lo,
            hi=hi,
            metrics=done.metrics,
            chunk_s=seconds,
            done=g * p.n_iterations + hi,
            total=p.n_iterations * p.n_groups,
            checkpointed=checkpointed,
            params=host_state.params,
        )

    def train(state, lo, hi):
        """Iterations ``[lo, hi)`` into the host buffers: ``(state, seconds)``."""
        t0 = time.time()
        state, m = inputs.compiled(env_g, state, _span(lo, hi), ppo_g)
        m = parallel.to_host(m)
        for dst, src in zip(jax.tree.leaves(done.metrics), jax.tree.leaves(m)):
            dst[rows, lo:hi] = src[:, : hi - lo]
        return state, time.time() - t0

    for c in range(first_chunk, p.n_chunks):
        lo, hi = c * p.n_chunk, min((c + 1) * p.n_chunk, p.n_iterations)
        seconds, start = 0.0, lo
        if first_of_session and c == first_chunk and hi - lo > 1:
            # The session's first chunk: its first iteration alone (the same program, the rest
            # skipped), so a progress line and an ETA come within seconds of the compile.
            state, seconds = train(state, lo, lo + 1)
            start = lo + 1
            early = event(c, lo, lo + 1, seconds, False, parallel.to_host(state))
            for cb in callbacks:  # what they return is not a stop here: that takes effect at a checkpoint
                cb(early)
        state, more = train(state, start, hi)
        done.chunk_s.append(round(seconds + more, 3))
        group_done = c + 1 == p.n_chunks
        host_state = parallel.to_host(state)
        if group_done:
            for dst, src in zip(jax.tree.leaves(done.final_params), jax.tree.leaves(host_state.params)):
                dst[rows] = src
        nxt = (g + 1, 0) if group_done else (g, c + 1)
        save_checkpoint(
            ckpt,
            g * p.n_chunks + c + 1,
            {"state": host_state, "metrics": done.metrics, "final_params": done.final_params},
            {
                "group": nxt[0],
                "chunk": nxt[1],
                "config_hash": config_hash,
                "sweep": sweep.name,
                "hash_parts": sweep.hash_parts_with(p.layout),
                "chunk_wall_s": done.chunk_s,
                "tree_layout": CHECKPOINT_LAYOUT,
            },
        )
        finished = event(c, lo, hi, done.chunk_s[-1], True, host_state)
        if any([cb(finished) for cb in callbacks]):  # a list: every callback sees every chunk
            return True
    done.state = None
    return False


def _span(first: int, stop: int) -> jax.Array:
    """The chunk program's ``[first, stop]`` (:func:`make_chunk_fn`)."""
    return jnp.array([first, stop], jnp.int32)


def _final_results(
    sweep: ResolvedSweep, p: Plan, inputs: _Inputs, done: _Progress, compile_s: float, wall_s: float
) -> SweepResult:
    """The finished runs (padding dropped) with their final evaluations. From host arrays:
    every process evaluates every run on its own device, so to_host has nothing to gather."""
    take = lambda tree: jax.tree.map(lambda x: np.asarray(x)[: p.n_runs], tree)
    metrics, final_params = take(done.metrics), take(done.final_params)
    ev, trace, seg, gen = parallel.to_host(jax.jit(jax.vmap(_final_evaluation))(take(inputs.env), final_params))
    return SweepResult(
        spec=sweep,
        config=sweep.config,
        metrics=metrics,
        final_params=final_params,
        diverged_at=diverged_at(metrics, sweep.config),
        final_eval=ev,
        final_trace=trace,
        segments=seg,
        generalization=np.asarray(gen),
        compile_s=compile_s,
        wall_s=wall_s,
        device=describe_devices(),
        chunk_s=done.chunk_s,
        layout=p.layout,
    )


def run_sweep(
    sweep: ResolvedSweep,
    out,
    resume: bool = False,
    max_parallel: int | None = None,
    stop_after_chunks: int | None = None,
    progress: Progress | None = None,
    log_dir: bool = True,
    fallback: bool = False,
    callbacks=(),
    program: str = "per-device",
):
    """Train every run of ``sweep``, checkpointing into ``out/checkpoint`` after every chunk:
    restore or initialise, train each group, evaluate the final policies.

    ``max_parallel`` bounds the runs trained at once; more runs go in successive groups
    (default :func:`aero_jax.sweep.parallel.default_runs_at_once`: all on an accelerator,
    cache-sized groups on a CPU host).
    Returns a :class:`SweepResult`, or None when stopped by ``stop_after_chunks`` (this is
    how the tests interrupt a sweep). With several processes every one calls this alike and
    gets the same result; only process 0 prints progress and writes files. With ``log_dir``
    process 0 keeps ``out/progress.csv`` and ``out/tb/`` (:mod:`aero_jax.sweep.live_log`) current.
    ``fallback`` resumes from the newest intact checkpoint when the latest is damaged or its
    pointer deleted (``--fallback``). ``callbacks``: functions of a :class:`ChunkDone`, called
    on process 0 and every other alike after each chunk (after the live log and the progress
    line); one that returns True stops the training there (None is returned, the checkpoint
    holds the chunk). The live log, the progress lines and ``stop_after_chunks`` are callbacks
    of this seam too.
    ``program``: :func:`plan`'s.
    """
    out = Path(out)
    mesh = parallel.run_mesh()
    p = plan(sweep, mesh, max_parallel, program)
    init_fn = make_init_fn(sweep.config, mesh)
    inputs = _Inputs(
        env=_pad_runs(sweep.run_env_params(), p.n_rows),
        keys=_pad_runs(run_keys(sweep), p.n_rows),
        ppo_runs=_pad_runs(sweep.per_run_ppo, p.n_rows),
        init_fn=init_fn,
        chunk_fn=make_chunk_fn(sweep.config, p.n_chunk, mesh, per_device=program == "per-device"),
    )
    ckpt = Checkpointer(out / CHECKPOINT_DIR)
    progress = progress or Progress(sweep, sweep.config, p.n_groups)
    done = _restore_or_init(sweep, p, inputs, ckpt, out, resume, fallback)
    log = _open_log(sweep, p, done, out) if parallel.is_main_process() and log_dir else None
    seam = [
        *([live_log_callback(log)] if log is not None else []),
        _progress_callback(progress, p.n_runs),
        *callbacks,
        *([stop_after(stop_after_chunks)] if stop_after_chunks is not None else []),
    ]
    t_start = time.time()
    try:
        for g in range(done.group, p.n_groups):
            if _train_group(sweep, p, inputs, mesh, g, done, ckpt, progress, seam):
                return None
    finally:
        if log is not None:
            log.close()
    compile_s = progress.start[0] - t_start if progress.start else 0.0
    return _final_results(sweep, p, inputs, done, compile_s, time.time() - t_start)


def _open_log(sweep: ResolvedSweep, p: Plan, done: _Progress, out: Path) -> LiveLog:
    """The live logs, rebuilt from what the checkpoint holds (nothing on a fresh start)."""
    rates = np.asarray(sweep.per_run_ppo.get("learning_rate", np.full(sweep.n_runs, sweep.config.learning_rate)))
    log = LiveLog(
        out,
        sweep.arm_names,
        sweep.seeds,
        sweep.config.n_steps,
        learning_rates=rates[: sweep.n_runs],
        chunk_iterations=p.n_chunk,
    )
    trained = [
        (
            range(g * p.group, min((g + 1) * p.group, p.n_runs)),
            p.n_iterations if g < done.group else min(done.chunk * p.n_chunk, p.n_iterations),
        )
        for g in range(min(done.group + 1, p.n_groups))
    ]
    log.rebuild(done.metrics, [t for t in trained if t[1] > 0], done.chunk_s)
    return log
