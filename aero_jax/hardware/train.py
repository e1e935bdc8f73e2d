"""PPO on the device: host-side rollouts in real time, the jitted SB3 update in between.

One iteration, as SB3's ``learn`` loop does it with one environment, and as
:func:`aero_jax.learner.ppo.ppo_iteration` does it in simulation:

1. if an EvalCallback step (every ``eval_freq`` = 10,000 steps) falls in this rollout, the
   policy that will collect it runs the 80 s profile on the device first
   (:mod:`aero_jax.hardware.device_eval`) and, for comparison, on the JAX model;
2. the host collects ``n_steps`` (2048) transitions in real time: ``action = mean + std * eps``
   in numpy, the unclipped action stored, the Box clip and the safety clamp on the way to the
   motors, SB3's auto-reset at episode ends (a safety stop ends the episode as a termination
   with the formulation's termination reward, scaled by at most 1/(1 - gamma) = 100 steps:
   ``SafetyConfig.stop_mode``);
3. the motors go to 0 V and the amplifier is disabled while the same
   :func:`aero_jax.learner.ppo.ppo_update` the simulation sweep uses runs under ``jit`` on a
   :class:`aero_jax.learner.ppo.Rollout` built from the host arrays (values and log-probs from
   ``aero_jax.learner.networks`` with the collecting parameters, ``reward += gamma V(final obs)`` on
   truncation: SB3's timeout bootstrap, issue #633);
4. the train state (params, Adam state, keys, host RNG, history) is checkpointed atomically
   (:class:`aero_jax.store.checkpointer.Checkpointer`), so a crash loses at most the current rollout
   and ``--resume`` continues from the last completed update. The update, the checkpoint and
   the metrics line form one section over which Ctrl-C and SIGTERM are held
   (:class:`~aero_jax.hardware.safety.DeferInterrupt`): an interrupt never tears down the jitted
   call (inside XLA's compile that was a segfault) and never separates the checkpoint from its
   ``metrics.jsonl`` line.

What was logged is what happened: each checkpoint records how far ``transitions.csv`` had got;
a resume (or a fresh start over a run that never reached its first checkpoint) moves the rows
after that point, those of the abandoned attempt, to ``transitions.abandoned.csv``
(:func:`~aero_jax.hardware.logs.set_aside_after`, logged as ``transitions_set_aside``), and
rewrites ``metrics.jsonl`` from the checkpoint's history.

Output directory: ``run.json`` (what was run), ``checkpoints/``, ``transitions.csv`` (every
period), ``events.jsonl``, ``metrics.jsonl`` (one line per update), the live logs the sweep
writes too (:mod:`aero_jax.store.scalar_log`: ``progress.csv`` and TensorBoard events under
``tb/``, SB3's scalar names, one row and step per update, rewritten from the checkpoint's history
on a resume: ``tensorboard --logdir OUT/tb`` while it trains), ``evals/eval_NNNNNN.npz``
(each evaluation's trace), ``trace.png`` (the last evaluation), ``learning_curve.png`` and
``summary.json`` (``arm``, ``steps_to_4``, ``deviation`` [deg] and ``voltage`` [V] of the last
evaluation, ``steps``, the same policy's numbers on the JAX model, safety stops, overruns,
``wall_s`` and ``device_time_s``: the device clock's time, simulated with ``--no-realtime``;
the session's ``packages``, ``platform``, ``machine`` and ``peak_rss_gib``:
:func:`aero_jax.store.provenance.record`).

:func:`train` conducts: :func:`_open` (check, set aside, resume or start), :func:`_iteration`
per rollout (:func:`_evaluate`, :func:`_collect`, :func:`_update`, :func:`_checkpoint`),
:func:`_finish` (the summary and plots).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
import uuid
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from aero_jax.config import hms
from aero_jax.hardware.backend import RecoveryLimitExceeded
from aero_jax.hardware.device_eval import run_device_eval
from aero_jax.hardware.host_env import Device, HostEnv
from aero_jax.hardware.logs import DiskFull, EventLog, TransitionLog, close_quietly, set_aside_after
from aero_jax.hardware.plots import plot_learning_curve
from aero_jax.hardware.policy_np import NumpyPolicy, to_numpy
from aero_jax.hardware.safety import DeferInterrupt, SafetyConfig
from aero_jax.learner import networks, ppo
from aero_jax.store import provenance, scalar_log
from aero_jax.store.checkpointer import Checkpointer, canonical, json_normal, sha256_bytes
from aero_jax.store.files import atomic_write_json, atomic_write_text
from aero_jax.task import env as env_lib
from aero_jax.task import evaluation, figures, paper

log = logging.getLogger("aero_jax.hardware")

LIVE_KEYS = ["arm", "seed", "iteration", "env_steps"]
UPDATE_TAGS = ("train/loss", "train/explained_variance", "train/std")
"""SB3's tags of :data:`aero_jax.store.scalar_log.SB3_LOGGED` that the device's update records, as
the study does (:func:`aero_jax.learner.ppo.ppo_update_logged`; none for an update recorded before
them). SB3's ``rollout/ep_*_mean`` are the study's only: the device's episodes are not windowed."""
LIVE_TAGS = [
    *scalar_log.SCALARS,
    scalar_log.FPS,
    "eval/model_mean_deviation_deg",
    "rollout/safety_stops",
    *UPDATE_TAGS,
]
"""The live logs' columns: the sweep's (``aero_jax.sweep.live_log.COLUMNS``; ``arm`` is the run's
label, ``seed`` its ``--train-seed``), then the device's own: the same policy's deviation on the
JAX model at each evaluation, the safety stops of the rollout, then SB3's logged values of the
update (:data:`UPDATE_TAGS`). ``time/fps``: env steps per second of the iteration's wall time
(evaluation and update included)."""


def live_row(h: dict, label: str, seed: int, n_steps: int) -> scalar_log.Row:
    """The live-log row of one history entry of rollouts of ``n_steps`` (TensorBoard step: the
    env steps after it)."""
    values = scalar_log.sb3_values(h, evaluated=h.get("eval_step", -1) >= 0)
    it_s = h.get("iteration_s")
    values[scalar_log.FPS] = n_steps / it_s if it_s else math.nan
    model = h.get("model_deviation") if h.get("eval_step", -1) >= 0 else None
    values["eval/model_mean_deviation_deg"] = math.nan if model is None else float(model)
    values["rollout/safety_stops"] = float(h.get("safety_stops", 0))
    logged = scalar_log.sb3_logged(h)
    values.update({tag: logged[tag] for tag in UPDATE_TAGS})
    return scalar_log.Row(
        keys=(label, seed, int(h["iteration"]), int(h["steps"])), run=(), step=int(h["steps"]), values=values
    )


# --------------------------------------------------------------------------------------
# The update (jitted once per PPOConfig's static fields)
# --------------------------------------------------------------------------------------


@jax.jit
def host_update(
    config: ppo.PPOConfig,
    params,
    opt_state,
    obs,
    actions,
    rewards,
    terminated,
    truncated,
    final_obs,
    voltage,
    last_obs,
    key,
):
    """``ppo.ppo_update_logged`` (the update and SB3's logged values) on a rollout collected on the host.

    ``obs, final_obs: [T, 3]``, ``actions: [T, 1]`` (unclipped), ``rewards, voltage: [T]``,
    ``terminated, truncated: [T]`` bool, ``last_obs: [3]``. The post-processing is
    ``ppo.collect_rollout``'s (:func:`aero_jax.learner.ppo.finish_rollout`: values and log-probs
    under the collecting ``params``, the timeout bootstrap; the host does not keep the means, so
    they are recomputed here with the same params). Returns ``(params, opt_state, aux, stats)``.
    """
    rollout, last_value = ppo.finish_rollout(
        config,
        params,
        obs,
        actions,
        networks.action_mean(params, obs),
        rewards,
        terminated,
        truncated,
        final_obs,
        voltage,
        last_obs,
    )
    new_params, new_opt, aux, logged = ppo.ppo_update_logged(config, params, opt_state, rollout, last_value, key)
    stats = {**ppo.rollout_stats(rollout), **logged, "finite": ppo.all_finite(new_params, aux)}
    return new_params, new_opt, aux, stats


_model_eval = jax.jit(ppo.evaluate_policy)
# SB3's init under jit: eager, its unrolled Gram-Schmidt costs seconds of op-by-op dispatch.
_init_policy = jax.jit(networks.init_policy, static_argnums=(1,))


# --------------------------------------------------------------------------------------
# Setup
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class TrainSetup:
    """What to train. ``spec`` = ``{"preset": str, "overrides": {...}}`` for ``env.make_params``."""

    out: Path
    steps: int
    spec: dict
    config: ppo.PPOConfig
    safety: SafetyConfig
    seed: int = 0
    resume: bool = False
    fallback: bool = False  # a damaged newest checkpoint (or a deleted latest.json): resume from the newest intact one
    init_params: dict | None = None
    """Start from these policy params (numpy); None: SB3's fresh init."""
    init_from: str | None = None
    label: str = ""
    """The run's name in summary.json (``arm``)."""
    backend_info: dict = dataclasses.field(default_factory=dict)
    """Recorded in run.json (backend name, sim config, ...)."""
    log_fault: DiskFull | None = None
    """Fault injection: both logs fail with ENOSPC (``--fault logfail@N``)."""

    @property
    def env_params(self):
        return env_lib.make_params(self.spec["preset"], where="hardware train", **self.spec.get("overrides", {}))


def config_to_json(config: ppo.PPOConfig) -> dict:
    d = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    d["hidden"] = list(d["hidden"])
    return {k: (float(v) if isinstance(v, (jax.Array, np.ndarray)) else v) for k, v in d.items()}


def _config_from_json(d: dict) -> ppo.PPOConfig:
    d = dict(d)
    d["hidden"] = tuple(d["hidden"])
    return ppo.PPOConfig(**d)


def _template(config: ppo.PPOConfig):
    """Zeros in the shape of the checkpointed tree (the restore target)."""
    shapes = jax.eval_shape(lambda k: networks.init_policy(k, config.hidden), jax.random.PRNGKey(0))
    params = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    return {"params": params, "opt_state": ppo.make_optimizer(config).init(params), "key": np.zeros(2, np.uint32)}


RUN_CHECKSUM = "sha256"
"""``run.json``'s own checksum (of the rest of the record, :func:`~aero_jax.store.checkpointer.canonical`):
an edited ``learning_rate``, ``gamma`` or preset used to resume with the edited values."""


def _run_record(record: dict) -> dict:
    """``record`` with its checksum (what ``run.json`` holds)."""
    body = json_normal({k: v for k, v in record.items() if k != RUN_CHECKSUM})
    return {**body, RUN_CHECKSUM: sha256_bytes(canonical(body))}


def read_run_file(run_file) -> dict:
    """``run.json`` of a hardware run, checked: ``ValueError`` naming the file if it is not
    JSON, lacks ``spec`` / ``config``, or does not match its checksum (a record written before
    the checksum existed has none and is read as it is)."""
    run_file = Path(run_file)
    try:
        run = json.loads(run_file.read_text())
        if isinstance(run, dict) and RUN_CHECKSUM in run:
            body = {k: v for k, v in run.items() if k != RUN_CHECKSUM}
            if sha256_bytes(canonical(body)) != run[RUN_CHECKSUM]:
                raise ValueError(
                    f"{run_file}: edited or damaged (its {RUN_CHECKSUM} does not match its contents): "
                    f"the run's settings are those it trained with; train a new run into another --out "
                    f"to change them"
                )
        config = _config_from_json(run["config"])
        spec = run["spec"]
        if not isinstance(spec, dict) or "preset" not in spec:
            raise KeyError("spec.preset")
    except ValueError as err:
        if "edited or damaged" in str(err):
            raise
        raise ValueError(
            f"{run_file}: not a readable hardware run record ({type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else err!r})"
        ) from err
    except (OSError, KeyError, TypeError) as err:
        raise ValueError(
            f"{run_file}: not a readable hardware run record ({type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else err!r})"
        ) from err
    return {**run, "config_obj": config}


def load_run_policy(run_dir) -> tuple[dict, dict, ppo.PPOConfig]:
    """The policy params of a hardware run's latest checkpoint, its ``spec`` and config.
    Raises ``ValueError`` for a damaged ``run.json`` (and, from the checkpointer, for a damaged
    checkpoint), ``FileNotFoundError`` if the run has no checkpoint yet."""
    run_dir = Path(run_dir)
    run = read_run_file(run_dir / "run.json")
    config = run["config_obj"]
    tree, _ = Checkpointer(run_dir / "checkpoints").restore(_template(config))
    return to_numpy(tree["params"]), run["spec"], config


CLEAN_END_FILE = "transitions.clean_end.json"
"""Written when a session ends normally: ``{"step", "bytes"}`` of ``transitions.csv`` then."""


def _kept_bytes(out: Path, meta: dict | None) -> int:
    """How much of ``transitions.csv`` the run continues from: what the latest checkpoint
    recorded, or more if the session after it ended cleanly (0: no checkpoint)."""
    if meta is None:
        return 0
    keep = int(meta.get("transitions_bytes", 0) or 0)
    if "transitions_bytes" not in meta:  # a checkpoint from before this was recorded
        return (out / "transitions.csv").stat().st_size if (out / "transitions.csv").is_file() else 0
    try:
        clean = json.loads((out / CLEAN_END_FILE).read_text())
        if int(clean["step"]) == int(meta["step"]):
            keep = max(keep, int(clean["bytes"]))
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return keep


def validate_setup(setup: TrainSetup) -> dict | None:
    """Check ``setup`` against what is already in ``setup.out`` before anything is written;
    returns the latest checkpoint's metadata (None: a fresh start). Raises ``ValueError``
    (``FileExistsError`` for a checkpoint without ``resume``), one line naming the path."""
    out = Path(setup.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a directory; choose a directory")
    if setup.steps <= 0:
        raise ValueError(f"--steps must be a positive number of training steps, got {setup.steps}")
    meta = Checkpointer(out / "checkpoints").latest(fallback=setup.fallback) if out.is_dir() else None
    if meta is not None and not setup.resume:
        raise FileExistsError(
            f"{out}: holds a checkpoint at step {meta['step']}; pass --resume to continue it or choose another --out"
        )
    if setup.resume and meta is not None:
        run = read_run_file(out / "run.json")
        if run["spec"] != setup.spec:
            raise ValueError(
                f"{out / 'run.json'}: --resume with another formulation ({setup.spec}) than the run's ({run['spec']})"
            )
        _check_same_device_settings(out / "run.json", run, setup)
    return meta


RESUME_FREE_BACKEND_KEYS = ("faults", "realtime")
"""What a resume may change of ``run.json``'s ``backend``: the rehearsed faults, the twin's clock."""


def _check_same_device_settings(run_file: Path, run: dict, setup: TrainSetup) -> None:
    """A resume with other safety settings (``--max-voltage``, ``--safety-pitch-deg``, ...) or another
    twin (``--mismatch``, ``--latency-s``, ...) than ``run.json`` records used them silently while the
    record kept the old ones: ``ValueError`` naming the first difference."""
    from aero_jax.hardware.options import BACKEND_FLAGS, SAFETY_FLAGS  # the command line's names

    recorded = run.get("safety")
    given = json_normal(dataclasses.asdict(setup.safety))
    for key in sorted(given) if isinstance(recorded, dict) else ():
        if key in recorded and recorded[key] != given[key]:
            flag = SAFETY_FLAGS.get(key, f"SafetyConfig.{key}")
            raise ValueError(
                f"{run_file}: --resume with {flag} giving {key} = {given[key]!r}, the run trained with "
                f"{recorded[key]!r}; drop the option (or give the run's value) to continue it, or "
                f"train into another --out"
            )
    recorded = run.get("backend")
    if isinstance(recorded, dict) and setup.backend_info:
        given = json_normal(setup.backend_info)
        for key in sorted(set(given) | set(recorded)):
            if key in RESUME_FREE_BACKEND_KEYS or recorded.get(key) == given.get(key):
                continue
            flag = BACKEND_FLAGS.get(key, key)
            raise ValueError(
                f"{run_file}: --resume with {flag} giving {key} = {given.get(key)!r}, the run trained "
                f"on {recorded.get(key)!r}; drop the option (or give the run's value) to continue it, "
                f"or train into another --out"
            )


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None


def steps_to_threshold(history: list[dict], threshold: float = evaluation.THRESHOLD_DEG):
    evals = [h for h in history if h.get("eval_step", -1) >= 0 and h.get("eval_deviation") is not None]
    if not evals:
        return None
    first = ppo.steps_to_threshold(
        np.array([h["eval_step"] for h in evals]), np.array([h["eval_deviation"] for h in evals]), threshold
    )
    return None if int(first) < 0 else int(first)


def write_outputs(out: Path, history: list[dict], setup_label: str, steps: int, extra: dict) -> dict:
    """summary.json, metrics.jsonl (rewritten from the checkpointed history), the plots."""
    evals = [h for h in history if h.get("eval_step", -1) >= 0]
    last = evals[-1] if evals else {}
    summary = {
        "arm": setup_label,
        "steps_to_4": steps_to_threshold(history),
        "deviation": last.get("eval_deviation"),
        "voltage": last.get("eval_voltage"),
        "steps": steps,
        "last_eval_step": last.get("eval_step"),
        "model_deviation": last.get("model_deviation"),
        "model_voltage": last.get("model_voltage"),
        "safety_stops": int(sum(h.get("safety_stops", 0) for h in history)),
        "overruns": history[-1].get("overruns_total", 0) if history else 0,
        "paper_real_system": paper.REAL_SYSTEM,
        **extra,
    }
    atomic_write_json(out / "summary.json", summary)
    _write_metrics(out, history)
    if evals:
        plot_learning_curve(out / "learning_curve.png", history, setup_label)
        npz = out / "evals" / f"eval_{last['eval_step']:07d}.npz"
        if npz.is_file():
            tr = np.load(npz)
            trace = evaluation.EvalTrace(
                theta=tr["theta"], target=tr["target"], voltage=tr["voltage"], crashed=tr.get("crashed")
            )
            figures.plot_trace(
                trace,
                out / "trace.png",
                f"{setup_label}, evaluation at {last['eval_step']:,} steps: "
                f"{last['eval_deviation']:.2f} deg, {last['eval_voltage']:.2f} V",
            )
    return summary


# --------------------------------------------------------------------------------------
# The loop: open (resume or start), iterate (evaluate, collect, update), finish
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Run:
    """A training run between iterations: what the pieces of :func:`train` share."""

    setup: TrainSetup
    clock: object
    events: EventLog
    ck: Checkpointer
    config: ppo.PPOConfig
    rng: np.random.Generator
    wall0: float
    """``time.perf_counter()`` at the start of this session."""
    clock0: float
    """The device clock at the start of this session."""
    params: dict | None = None
    opt_state: object = None
    key: jax.Array | None = None
    history: list[dict] = dataclasses.field(default_factory=list)
    iteration: int = 0
    wall_before: float = 0.0
    """Wall time of earlier sessions of this run [s]."""
    device_before: float = 0.0
    """Device time of earlier sessions of this run [s]."""
    label: str = ""
    seed: int = 0
    run_id: str = ""  # run.json's: every checkpoint of the run carries it
    """The run's ``--train-seed`` (run.json's)."""
    env_params: object = None
    live: scalar_log.ScalarLog | None = None
    """``progress.csv`` and ``tb/``: one row per history entry."""
    session_steps0: int = 0
    """Env steps done when this session started (the ETA's rate counts this session's only)."""
    rate_from: tuple[float, int] | None = None
    """``(perf_counter, env steps)`` at the end of this session's first iteration: the ETA's
    rate is measured from there (the first iteration carries the update's compile)."""

    @property
    def out(self) -> Path:
        return Path(self.setup.out)

    @property
    def T(self) -> int:
        return self.config.n_steps

    @property
    def n_iter(self) -> int:
        return math.ceil(self.setup.steps / self.T)

    def wall_s(self) -> float:
        return self.wall_before + time.perf_counter() - self.wall0

    def device_time_s(self) -> float:
        return self.device_before + self.clock.now() - self.clock0


@dataclasses.dataclass
class _Buffers:
    """One rollout's host arrays (``T`` transitions), refilled every iteration."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: np.ndarray
    voltage: np.ndarray

    @classmethod
    def zeros(cls, T: int) -> "_Buffers":
        return cls(
            np.zeros((T, 3), np.float32),
            np.zeros((T, 1), np.float32),
            np.zeros(T, np.float32),
            np.zeros(T, bool),
            np.zeros(T, bool),
            np.zeros((T, 3), np.float32),
            np.zeros(T, np.float32),
        )

    def arrays(self) -> tuple:
        """In :func:`host_update`'s order."""
        return (self.obs, self.actions, self.rewards, self.terminated, self.truncated, self.final_obs, self.voltage)


def _write_metrics(out: Path, history: list[dict]) -> None:
    atomic_write_text(out / "metrics.jsonl", "".join(json.dumps(h) + "\n" for h in history))


def _open(setup: TrainSetup, clock) -> _Run:
    """Check ``setup`` against ``setup.out`` (before anything is written), set aside the rows of
    an abandoned attempt, then resume from the latest checkpoint or start afresh."""
    out = Path(setup.out)
    meta = validate_setup(setup)  # before anything is written
    out.mkdir(parents=True, exist_ok=True)
    ck = Checkpointer(out / "checkpoints")
    wall0 = time.perf_counter()
    rng = np.random.default_rng(setup.seed)
    clock0 = clock.now()
    events = EventLog(out / "events.jsonl", clock, fault=setup.log_fault)
    run = _Run(setup=setup, clock=clock, events=events, ck=ck, config=setup.config, rng=rng, wall0=wall0, clock0=clock0)
    if setup.resume and meta is not None:
        meta = _resume(run)  # the checkpoint restored: with --fallback an older one than latest.json's
    # The rows after that checkpoint belong to an attempt that is abandoned now, unless that
    # attempt ended cleanly after it (its closing rows are then part of the record).
    moved = set_aside_after(out / "transitions.csv", _kept_bytes(out, meta))
    if moved:
        events(
            "transitions_set_aside", rows=moved, to="transitions.abandoned.csv", after_step=(meta or {}).get("step", 0)
        )
    if not (setup.resume and meta is not None):
        _start(run)
    recorded = read_run_file(out / "run.json")
    run.run_id = recorded.get("run_id", "")
    run.label = setup.label or recorded.get("label", "")
    run.seed = int(recorded.get("seed", setup.seed))
    run.env_params = setup.env_params
    run.session_steps0 = run.iteration * run.T
    # The live logs are the checkpoint's history, rewritten: rows of an abandoned attempt go.
    run.live = scalar_log.ScalarLog(out, LIVE_KEYS, LIVE_TAGS)
    run.live.rebuild(live_row(h, run.label, run.seed, run.T) for h in run.history)
    return run


def _resume(run: _Run) -> dict:
    """The latest checkpoint's train state, RNG and history into ``run``; its metadata (the
    checkpoint a ``--fallback`` fell back to, where it did)."""
    recorded = read_run_file(run.out / "run.json")
    run.config = recorded["config_obj"]
    tree, meta = run.ck.restore(_template(run.config), fallback=run.setup.fallback)
    if recorded.get("run_id") and meta.get("run_id") != recorded["run_id"]:
        raise ValueError(
            f"{run.ck.directory}: step {meta['step']} belongs to another run (its run_id is not "
            f"{run.out / 'run.json'}'s): checkpoints copied between runs are not resumed"
        )
    run.params, run.opt_state, run.key = tree["params"], tree["opt_state"], jnp.asarray(tree["key"])
    run.iteration, run.history = meta["iteration"], meta["history"]
    run.wall_before, run.device_before = meta.get("wall_s", 0.0), meta.get("device_time_s", 0.0)
    run.rng.bit_generator.state = meta["rng"]
    # The checkpoint's history is the record: a line appended after it (none should be,
    # the two are written in one deferred section) or one missing goes now.
    _write_metrics(run.out, run.history)
    run.events("resume", iteration=run.iteration, steps=meta["step"])
    return meta


def _start(run: _Run) -> None:
    """A fresh train state (``setup.init_params`` or SB3's init) and ``run.json``."""
    setup, config = run.setup, run.config
    key = jax.random.PRNGKey(setup.seed)
    run.key, k_init = jax.random.split(key)
    if setup.init_params is not None:
        run.params = jax.tree.map(jnp.asarray, setup.init_params)
    else:
        run.params = _init_policy(k_init, tuple(config.hidden), log_std_init=config.log_std_init)
    run.opt_state = ppo.make_optimizer(config).init(run.params)
    atomic_write_json(
        run.out / "run.json",
        _run_record(
            {
                "spec": setup.spec,
                "config": config_to_json(config),
                "seed": setup.seed,
                "run_id": uuid.uuid4().hex,
                "safety": dataclasses.asdict(setup.safety),
                "label": setup.label,
                "init_from": setup.init_from,
                "backend": setup.backend_info,
            }
        ),
    )


def _evaluate(run: _Run, device: Device, policy: NumpyPolicy, it: int, eval_step: int) -> dict:
    """EvalCallback's evaluation: the 80 s profile on the device (its trace saved) and the same
    policy on the JAX model; the history entry's ``eval_*`` and ``model_*`` fields."""
    ev = run_device_eval(device, run.env_params, policy, iteration=it)
    ev.save(run.out / "evals" / f"eval_{eval_step:07d}.npz")
    model = jax.device_get(_model_eval(run.params, run.env_params))
    fields = dict(
        eval_step=int(eval_step),
        eval_deviation=ev.deviation_deg,
        eval_voltage=ev.voltage_mean,
        eval_crashed=ev.crashed_any,
        eval_settled=ev.settled,
        model_deviation=float(model.deviation_deg),
        model_voltage=float(model.voltage),
    )
    run.events(
        "eval",
        step=int(eval_step),
        deviation_deg=round(ev.deviation_deg, 4),
        voltage=round(ev.voltage_mean, 4),
        model_deviation_deg=round(float(model.deviation_deg), 4),
    )
    return fields


def _collect(run: _Run, train_env: HostEnv, policy: NumpyPolicy, obs, buf: _Buffers, it: int):
    """Rollout ``it``: ``T`` transitions on the device into ``buf``; returns the last obs."""
    steps_before = it * run.T
    for t in range(run.T):
        eps = run.rng.standard_normal(1, dtype=np.float32)
        action, _ = policy.sample(obs, eps)
        res = train_env.step(action, phase="train", iteration=it, step=steps_before + t + 1)
        buf.obs[t], buf.actions[t] = obs, action
        buf.rewards[t], buf.terminated[t], buf.truncated[t] = res.reward, res.terminated, res.truncated
        buf.final_obs[t], buf.voltage[t] = res.obs, res.voltage
        if res.done:  # SB3's DummyVecEnv resets at once and returns the reset obs
            obs = train_env.start_episode(settle=train_env.reset_mode(res.safety_stop or res.terminated))
        else:
            obs = res.obs
    return obs


def _update(run: _Run, buf: _Buffers, last_obs, it: int) -> tuple[dict, dict]:
    """The jitted PPO update on ``buf`` into ``run``; ``(aux, stats)`` on the host.
    ``FloatingPointError`` if it produced non-finite parameters or losses."""
    run.key, k_update = jax.random.split(run.key)
    run.params, run.opt_state, aux, stats = host_update(
        run.config, run.params, run.opt_state, *buf.arrays(), last_obs, k_update
    )
    aux, stats = jax.device_get((aux, stats))
    if not bool(stats["finite"]):
        raise FloatingPointError(
            f"PPO update {it} produced non-finite parameters or losses; the last finite state is checkpointed"
        )
    return aux, stats


def _checkpoint(run: _Run, entry: dict, it: int, step: int, rows_bytes: int) -> None:
    """``entry`` into the history, the train state checkpointed, the metrics line appended."""
    run.history.append({k: (_f(v) if isinstance(v, float) else v) for k, v in entry.items()})
    run.ck.save(
        step,
        {"params": run.params, "opt_state": run.opt_state, "key": run.key},
        {
            "iteration": it + 1,
            "history": run.history,
            "rng": run.rng.bit_generator.state,
            "wall_s": run.wall_s(),
            "device_time_s": run.device_time_s(),
            "transitions_bytes": rows_bytes,
            **({"run_id": run.run_id} if run.run_id else {}),
        },
    )
    with open(run.out / "metrics.jsonl", "a") as fh:
        fh.write(json.dumps(run.history[-1]) + "\n")


def _iteration(
    run: _Run,
    device: Device,
    train_env: HostEnv,
    transitions: TransitionLog,
    buf: _Buffers,
    policy: NumpyPolicy,
    obs,
    it: int,
):
    """One PPO iteration as SB3's ``learn`` has it (module docstring, steps 1-4); returns the
    next ``(policy, obs)``."""
    t_iter = time.perf_counter()
    # EvalCallback's timing, as ppo.ppo_iteration has it.
    steps_after, eval_step, has_eval = ppo.eval_callback_step(run.config, it)
    entry = {"iteration": it, "steps": steps_after, "eval_step": -1}
    if has_eval:
        entry.update(_evaluate(run, device, policy, it, eval_step))
    if not device.enabled:  # after the update or the evaluation: 0 V, amplifier off
        device.resume()
        obs = train_env.observe_now()  # the episode continues from a fresh reading
    device.ticker.new_phase()
    stops_before = device.safety_stops
    obs = _collect(run, train_env, policy, obs, buf, it)
    device.pause("ppo update")
    transitions.sync()
    rows_bytes = transitions.tell()  # the rows this checkpoint continues from
    # One section with Ctrl-C and SIGTERM held: the jitted update (never torn down
    # mid-compile), the checkpoint, the metrics line. A signal is delivered after.
    with DeferInterrupt():
        t_update = time.perf_counter()
        aux, stats = _update(run, buf, obs, it)
        policy = NumpyPolicy(to_numpy(run.params))
        entry.update({k: float(v) for k, v in aux.items()})
        entry.update(
            rollout_reward=float(stats["rollout_reward"]),
            rollout_voltage=float(stats["rollout_voltage"]),
            episodes=int(stats["episodes"]),
            **{name: float(stats[name]) for name in ("loss", "explained_variance", "std")},
            safety_stops=device.safety_stops - stops_before,
            overruns_total=device.ticker.overruns_total,
            update_s=round(time.perf_counter() - t_update, 3),
            iteration_s=round(time.perf_counter() - t_iter, 3),
        )
        _checkpoint(run, entry, it, steps_after, rows_bytes)
        run.live.append([live_row(run.history[-1], run.label, run.seed, run.T)])
    log.info("%s", _progress_line(run, it))
    return policy, obs


def _progress_line(run: _Run, it: int) -> str:
    """The line after iteration ``it``: steps done of the total, elapsed time (all sessions), the
    ETA from this session's measured rate (evaluations and updates included; from the end of the
    session's first iteration on, which it records in ``run.rate_from``), the rollout's
    episodes and safety stops (expected while learning: counted here, each in events.jsonl),
    the last evaluation."""
    h = run.history[-1]
    done, total = int(h["steps"]), run.n_iter * run.T
    now = time.perf_counter()
    t0, steps0 = run.rate_from or (run.wall0, run.session_steps0)
    rate = (done - steps0) / (now - t0) if now > t0 and done > steps0 else math.nan
    if run.rate_from is None:
        run.rate_from = (now, done)
    eta = (total - done) / rate if rate > 0 else math.nan
    last = next((e for e in reversed(run.history) if e.get("eval_step", -1) >= 0), None)
    ev = (
        "no evaluation yet"
        if last is None or last.get("eval_deviation") is None
        else f"last eval {last['eval_deviation']:.2f} deg at {last['eval_step']:,} steps"
    )
    speed = f"{rate:,.0f}" if math.isfinite(rate) else "?"
    return (
        f"iteration {it + 1}/{run.n_iter}: {done:,}/{total:,} steps ({100 * done / total:.0f}%), "
        f"elapsed {hms(run.wall_s())}, ETA {hms(eta)} at {speed} steps/s; "
        f"{h.get('episodes', 0)} episodes, {h.get('safety_stops', 0)} safety stops; {ev}"
    )


def _finish(run: _Run) -> dict:
    """``summary.json``, ``metrics.jsonl`` and the plots (:func:`write_outputs`); the summary."""
    return write_outputs(
        run.out,
        run.history,
        run.label,
        len(run.history) * run.T,
        {
            "wall_s": round(run.wall_s(), 1),
            "device_time_s": round(run.device_time_s(), 1),
            "backend": run.setup.backend_info.get("name"),
            **provenance.record(),
        },
    )


def train(backend, clock, setup: TrainSetup) -> dict:
    """Train on ``backend`` (opened here) with ``clock``; returns the summary dict."""
    run = _open(setup, clock)
    if run.iteration >= run.n_iter:
        run.events("nothing_to_do", iteration=run.iteration, n_iterations=run.n_iter)
        close_quietly(run.events, run.live)
        return _finish(run)
    log.info(
        "training %s steps: %d rollouts of %d%s; live logs %s and %s (tensorboard --logdir %s)",
        f"{run.n_iter * run.T:,}",
        run.n_iter,
        run.T,
        f", resuming after rollout {run.iteration}" if run.iteration else "",
        run.out / scalar_log.PROGRESS,
        run.out / scalar_log.TB_DIR,
        run.out / scalar_log.TB_DIR,
    )
    transitions = TransitionLog(run.out / "transitions.csv", fault=setup.log_fault)
    device = Device(
        backend,
        clock,
        setup.safety,
        transitions,
        run.events,
        period=float(run.env_params.plant.dt),
        plant=run.env_params.plant,
    )
    policy = NumpyPolicy(to_numpy(run.params))
    buf = _Buffers.zeros(run.T)
    # Everything that may call JAX before the device opens: from the start-up hold on, the
    # amplifier is on and the next period is due within 0.1 s (the watchdog cuts at 0.5 s).
    train_env = HostEnv(device, run.env_params, noise=lambda: run.rng.random(env_lib.NOISE_DIM, dtype=np.float32))
    policy.sample(train_env.observe_now(), np.zeros(1, np.float32))  # numpy's first call, off the clock
    try:
        with device:
            # The beam must rest where it was zeroed before anything drives it: one held still
            # while the encoder was zeroed and let go after the start-up check then falls, and a
            # run from that zero drove the real end stop at up to 24 V (issue 38).
            if not device.settle(mode="rest"):
                raise RecoveryLimitExceeded(
                    f"at start-up the beam did not come to rest near 0 deg at 0 V within "
                    f"{setup.safety.settle_timeout_steps} periods (last reading {math.degrees(device.theta):.1f} deg): "
                    f"the zero disagrees with the beam's rest pose (a beam held or moving when it was zeroed?); "
                    f"nothing was driven"
                )
            obs = train_env.start_episode(settle=None)
            for it in range(run.iteration, run.n_iter):
                policy, obs = _iteration(run, device, train_env, transitions, buf, policy, obs, it)
        # A clean end: the rows after the last checkpoint (the safe stop's) are not abandoned.
        transitions.sync()
        atomic_write_json(run.out / CLEAN_END_FILE, {"step": len(run.history) * run.T, "bytes": transitions.tell()})
    finally:
        close_quietly(transitions, run.events, run.live)
    return _finish(run)
