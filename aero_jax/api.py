"""Python first: train one configuration, evaluate, save and load, as SB3 users do.

    import aero_jax

    trained = aero_jax.train("new_setting+action_penalty", seeds=2, steps=100_000)
    trained.final_deviation_deg          # [seeds] the final policies on the 80 s profile [deg]
    policy = trained.policy(seed=0)      # a LoadedPolicy: .act(obs) volts, .predict(obs) as SB3
    best = trained.policy(seed=0, best=True)   # the best in-training evaluation's (EvalCallback's best_model)
    print(aero_jax.evaluate(policy, episodes=5))
    aero_jax.save(trained, "runs/mine")  # what load_policy, export and the GIF command read
    policy = aero_jax.load("runs/mine", seed=0)

:func:`train` is the study's runner (:func:`aero_jax.sweep.runner.run_sweep`) on one arm: the
seeds train at once in one compiled program, with the study's numbers (the same keys: seed s
starts from ``PRNGKey(seed + s)``, as an SB3 study seeds run s). ``**overrides`` are
environment fields (:func:`aero_jax.env.make_params`: formulation and plant, ``NAME_deg``) and
PPO fields (:class:`aero_jax.learner.ppo.PPOConfig`), as the sweep's ``--set`` takes them.

The best policy by evaluation: SB3's ``EvalCallback`` saves ``best_model`` when an evaluation's
mean reward beats the best so far; here each seed keeps the parameters of its lowest-deviation
in-training evaluation (the policy that was evaluated: the one collecting that rollout). They are
tracked on the host between chunks of one iteration, so nothing of the compiled program changes.
"""

from __future__ import annotations

import dataclasses
import io
import math
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from aero_jax.config import ConfigError

__all__ = ["Trained", "Evaluation", "train", "evaluate", "save", "load"]

BEST_DIR = "best"
"""Where :func:`save` puts the best policies by evaluation, beside the final ones."""


@dataclasses.dataclass(frozen=True)
class Trained:
    """What :func:`train` returns: every seed's final and best policy and its metrics.

    Arrays have the seed axis first (``[seeds, ...]``, numpy); ``metrics`` are the per-iteration
    :class:`aero_jax.learner.ppo.IterationMetrics` ``[seeds, iterations]`` (with what SB3's logger
    reports: ``ep_rew_mean``, ``ep_len_mean``, ``loss``, ``explained_variance``, ``std``).
    """

    preset: str
    overrides: dict
    """The environment fields set (beside the preset's)."""
    ppo: dict
    """The PPO fields set (beside SB3's defaults)."""
    seeds: int
    seed: int
    """The first seed: seed s of ``seeds`` trained from ``PRNGKey(seed + s)``."""
    params: dict
    """The final policies ``{"actor", "critic", "log_std"}`` ``[seeds, ...]``."""
    best_params: dict
    """Each seed's policy of its best (lowest deviation) in-training evaluation ``[seeds, ...]``."""
    best_step: np.ndarray
    """``[seeds]`` the env step of that evaluation."""
    best_deviation_deg: np.ndarray
    """``[seeds]`` its mean deviation on the 80 s profile [deg]."""
    final_deviation_deg: np.ndarray
    """``[seeds]`` the final policy on the 80 s profile [deg] (``eval_trace.png``'s number)."""
    final_voltage: np.ndarray
    """``[seeds]`` its mean |V| [V]."""
    eval_steps: np.ndarray
    """``[evaluations]`` the env steps of the in-training evaluations."""
    eval_deviation_deg: np.ndarray
    """``[seeds, evaluations]`` their mean deviations [deg]."""
    metrics: Any
    env_params: Any
    """The training environment (:class:`aero_jax.env.EnvParams`)."""
    hidden: tuple
    steps_per_run: int

    def policy(self, seed: int = 0, best: bool = False):
        """Seed ``seed``'s final policy (``best``: the best by evaluation) as a
        :class:`aero_jax.learner.policy_files.LoadedPolicy` (``act``, ``predict``)."""
        from aero_jax.learner.policy_files import LoadedPolicy
        from aero_jax.task import evaluation

        if not 0 <= seed < self.seeds:
            raise ValueError(f"seed {seed} out of range; valid seeds: 0..{self.seeds - 1}")
        tree = self.best_params if best else self.params
        import jax

        params = jax.tree.map(lambda x: np.asarray(x[seed]), tree)
        return LoadedPolicy(
            params=params,
            env_params=evaluation.eval_params(self.env_params),
            arm=self.preset,
            seed=seed,
            hidden=self.hidden,
            train_env_params=self.env_params,
        )


def _split_overrides(overrides: dict) -> tuple[dict, dict]:
    """``(environment fields, PPO fields)``; ConfigError naming the valid ones otherwise."""
    from aero_jax.learner import ppo
    from aero_jax.task import env as env_lib

    env_over, ppo_over = {}, {}
    for name, value in overrides.items():
        if name in ppo.FIELDS:
            ppo_over[name] = list(value) if isinstance(value, tuple) else value
        elif name in env_lib.field_names():
            env_over[name] = value
        else:
            raise ConfigError(
                f"aero_jax.train: unknown field {name!r}; environment fields: "
                f"{', '.join(env_lib.field_names())}; PPO fields: {', '.join(sorted(ppo.FIELDS))}"
            )
    for key in ("total_timesteps", "eval_freq"):
        if key in ppo_over:
            raise ConfigError(f"aero_jax.train: {key} is an argument ({'steps' if key == 'total_timesteps' else key}=)")
    return env_over, ppo_over


def _resolved(preset: str, seeds: int, steps: int, eval_freq: int, seed: int, overrides: dict):
    """The one-arm study of :func:`train`, resolved (every value checked)."""
    from aero_jax.sweep import spec as sweep_spec

    @dataclasses.dataclass(frozen=True)
    class _PythonSweep(sweep_spec.SweepSpec):
        def display_path(self, out) -> str:  # no sweep file: the manifest names the call
            return self.path

    env_over, ppo_over = _split_overrides(overrides)
    for name, value, low in (("seeds", seeds, 1), ("steps", steps, 1), ("eval_freq", eval_freq, 1), ("seed", seed, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ConfigError(f"aero_jax.train: {name} = {value!r}; give an integer >= {low}")
    arm = sweep_spec.ArmSpec(name=preset, preset=preset, overrides=env_over, reference=None, label=preset)
    spec = _PythonSweep(
        name=preset,
        path=f"aero_jax.train({preset!r})",
        arms=(arm,),
        seeds=int(seeds),
        total_timesteps=int(steps),
        eval_freq=int(eval_freq),
        chunk_iterations=1,
        seed_offset=int(seed),
        ppo_overrides=ppo_over,
    )
    from aero_jax.task import env as env_lib

    if preset not in env_lib.preset_names():
        raise ConfigError(
            f"aero_jax.train: unknown preset {preset!r}; valid presets: {', '.join(env_lib.preset_names())}"
        )
    return spec.resolve()


class _BestByEvaluation:
    """A runner callback: each run's parameters at its best in-training evaluation so far.

    The evaluation of iteration ``i`` scores the parameters the iteration started from (those
    after iteration ``i - 1``, or the initial ones); with chunks of one iteration the callback
    has seen them at the previous chunk. NaN (no evaluation) never wins."""

    def __init__(self, sweep):
        import jax

        from aero_jax.learner import ppo
        from aero_jax.sweep import runner

        env = sweep.run_env_params()
        init = jax.jit(jax.vmap(lambda e, k: ppo.init_train_state(sweep.config, e, k).params))
        self.initial = jax.tree.map(np.asarray, init(env, runner.run_keys(sweep)))
        self.params = jax.tree.map(np.copy, self.initial)
        self.dev = np.full(sweep.n_runs, np.inf)
        self.step = np.full(sweep.n_runs, -1, np.int64)
        self.previous = None  # the parameters after the previous chunk [group rows]

    def __call__(self, event) -> None:
        import jax

        if not event.checkpointed:
            return
        runs = np.arange(event.runs.start, event.runs.stop)
        local = runs - event.group * jax.tree.leaves(event.params)[0].shape[0]
        if event.lo == 0:  # a group's first iteration started from the initial parameters
            self.previous = jax.tree.map(lambda x: x[runs], self.initial)
        else:
            self.previous = jax.tree.map(lambda x: np.asarray(x)[local], self.previous_group)
        for it in range(event.lo, event.hi):
            dev = np.asarray(event.metrics.eval_deviation)[runs, it]
            has = np.asarray(event.metrics.eval_step)[runs, it] >= 0
            with np.errstate(invalid="ignore"):
                better = has & (dev < self.dev[runs])
            for dst, src in zip(jax.tree.leaves(self.params), jax.tree.leaves(self.previous)):
                dst[runs[better]] = src[better]
            self.dev[runs[better]] = dev[better]
            self.step[runs[better]] = np.asarray(event.metrics.eval_step)[runs, it][better]
        self.previous_group = jax.tree.map(np.asarray, event.params)

    previous_group = None


def train(
    preset: str = "new_setting+action_penalty",
    *,
    seeds: int = 1,
    steps: int = 1_000_000,
    eval_freq: int = 10_000,
    seed: int = 0,
    out=None,
    progress: bool = True,
    **overrides,
) -> Trained:
    """Train ``seeds`` runs of ``preset`` for ``steps`` env steps each (rounded up to whole
    rollouts, as SB3 does), evaluating every ``eval_freq`` steps on the 80 s profile.

    ``**overrides``: environment and PPO fields (``dead_zone=1.0``, ``learning_rate=1e-4``,
    ``hidden=[32, 32]``). ``out``: a new or empty directory that receives what ``python -m
    aero_jax.sweep`` writes (tables, figures, ``metrics.npz``, ``policies/``, the live logs) and
    the best policies in ``out/best/``; default a temporary directory, deleted on return.
    ``progress``: the progress lines on stderr. Raises :class:`aero_jax.config.ConfigError`
    (a ``ValueError``) naming a bad preset, field or value before anything compiles.
    """
    from aero_jax.store.checkpointer import Checkpointer
    from aero_jax.sweep import outputs, runner

    sweep = _resolved(preset, seeds, steps, eval_freq, seed, overrides)
    temporary = out is None
    where = Path(tempfile.mkdtemp(prefix="aero_jax_train_")) if temporary else Path(out)
    try:
        runner.prepare_out_dir(where, resume=False, force=False)
        quiet = None if progress else io.StringIO()
        best = _BestByEvaluation(sweep)
        result = runner.run_sweep(
            sweep,
            where,
            progress=runner.Progress(sweep, sweep.config, stream=quiet),
            log_dir=not temporary,
            callbacks=[best],
        )
        if not temporary:
            outputs.write_outputs(result, where, [])
            Checkpointer(where / runner.CHECKPOINT_DIR).prune_to_latest()
    finally:
        if temporary:
            shutil.rmtree(where, ignore_errors=True)
    trained = _trained(sweep, result, best)
    if not temporary:
        _save_params(trained, where / BEST_DIR, trained.best_params)
    return trained


def _trained(sweep, result, best: _BestByEvaluation) -> Trained:
    import jax

    m = result.metrics
    has = np.asarray(m.eval_step)[0] >= 0
    arm = sweep.arms[0]
    return Trained(
        preset=arm.preset,
        overrides=dict(arm.overrides),
        ppo=dict(sweep.spec.ppo_overrides),
        seeds=sweep.seeds,
        seed=sweep.spec.seed_offset,
        params=jax.tree.map(np.asarray, result.final_params),
        best_params=best.params,
        best_step=best.step,
        best_deviation_deg=np.where(np.isfinite(best.dev), best.dev, np.nan),
        final_deviation_deg=np.asarray(result.final_eval.deviation_deg),
        final_voltage=np.asarray(result.final_eval.voltage),
        eval_steps=np.asarray(m.eval_step)[0, has],
        eval_deviation_deg=np.asarray(m.eval_deviation)[:, has],
        metrics=m,
        env_params=arm.env_params(),
        hidden=tuple(result.config.hidden),
        steps_per_run=result.config.steps_per_run,
    )


def _save_params(trained: Trained, path: Path, params: dict) -> None:
    """``params [seeds, ...]`` as a one-arm sweep's ``policies/`` and ``policies.json``."""
    import jax

    from aero_jax.learner import policy_files

    spec = {"preset": trained.preset, "overrides": trained.overrides}
    policy_files.save_policies(
        path,
        jax.tree.map(lambda x: np.asarray(x)[None], params),
        [trained.preset],
        {trained.preset: spec},
        trained.seeds,
        trained.hidden,
    )


def save(trained: Trained, path) -> Path:
    """Write ``trained``'s final policies to ``path`` (``policies/``, ``policies.json``: what
    :func:`load`, :func:`aero_jax.learner.policy_files.load_policy`, ``python -m
    aero_jax.export`` and ``python -m aero_jax.tools.video`` read) and the best ones by evaluation
    to ``path/best/`` (the same layout). Refuses (``ConfigError``) a ``path`` that holds anything
    but an earlier save's files."""
    path = Path(path)
    if path.exists() and (
        not path.is_dir() or any(p.name not in ("policies", "policies.json", BEST_DIR) for p in path.iterdir())
    ):
        raise ConfigError(f"{path}: exists and holds other files than a saved policy; give a new directory")
    _save_params(trained, path, trained.params)
    _save_params(trained, path / BEST_DIR, trained.best_params)
    return path


def load(path, seed: int = 0, best: bool = False):
    """The policy of ``seed`` saved by :func:`save` or :func:`train` (``out=``), or of a one-arm
    sweep's output directory (``best``: the best by evaluation, ``path/best/``), as a
    :class:`aero_jax.learner.policy_files.LoadedPolicy`. Raises ``ValueError`` naming the
    valid seeds, ``FileNotFoundError`` when there is nothing saved there."""
    from aero_jax.learner import policy_files

    path = Path(path) / BEST_DIR if best else Path(path)
    index = policy_files.read_policies_index(path)
    if len(index["arms"]) != 1:
        raise ValueError(
            f"{path}: holds {len(index['arms'])} arms ({', '.join(index['arms'])}); use "
            f"aero_jax.learner.policy_files.load_policy(path, arm, seed)"
        )
    return policy_files.load_policy(path, index["arms"][0], seed)


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """What :func:`evaluate` returns (SB3's ``evaluate_policy`` gives ``mean_reward,
    std_reward``; the study's numbers are the deviation and the voltage)."""

    mean_reward: float
    std_reward: float
    mean_deviation_deg: float
    """Mean over the episodes of each one's mean |theta - r| [deg]."""
    mean_abs_voltage: float
    episode_rewards: np.ndarray
    episode_lengths: np.ndarray
    episode_deviation_deg: np.ndarray

    def __str__(self) -> str:
        n = len(self.episode_rewards)
        return (
            f"{n} episode{'s' if n != 1 else ''}: mean reward {self.mean_reward:.2f} +- {self.std_reward:.2f}, "
            f"mean deviation {self.mean_deviation_deg:.2f} deg, mean |V| {self.mean_abs_voltage:.2f} V"
        )


def evaluate(policy, env_params=None, episodes: int = 1, seed: int = 0, deterministic: bool = True) -> Evaluation:
    """Run ``policy`` (a :class:`~aero_jax.learner.policy_files.LoadedPolicy`, e.g. from
    :func:`load` or :meth:`Trained.policy`) for ``episodes`` episodes, as SB3's
    ``evaluate_policy(model, env, n_eval_episodes)`` does.

    The environment is ``env_params`` (default the policy's evaluation environment, the
    paper's: the Baseline task with the policy's own scaling). With the default, episode 0 is
    the fixed 80 s profile (the study's evaluation, the same numbers) and the others random 80 s
    profiles (8 segments of 10 s, each target uniform in +-40 deg, drawn from ``seed``). The
    episodes run through the gymnasium adapter (:mod:`aero_jax.gym`): rewards and lengths are
    the environment's, a crash ends an episode (``terminated``).
    """
    from aero_jax.gym import Aero2PitchEnv

    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes = {episodes!r}; give an integer >= 1")
    base = policy.env_params if env_params is None else env_params
    profiles = [None]
    if env_params is None and episodes > 1:
        lim = math.radians(40.0)
        rng = np.random.default_rng(seed)
        n = len(np.asarray(base.formulation.profile))
        profiles += [rng.uniform(-lim, lim, n).astype(np.float32) for _ in range(episodes - 1)]
    scale = policy.deployed.obs_scale  # the env observes scaled, the policy takes raw observations
    rewards, lengths, devs, volts = [], [], [], []
    for k in range(episodes):
        params = base
        if k < len(profiles) and profiles[k] is not None:
            params = base.replace(formulation=base.formulation.replace(profile=profiles[k]))
        env = Aero2PitchEnv(params=params)
        obs, _ = env.reset(seed=seed + k)
        total, t, dev, volt, done = 0.0, 0, 0.0, 0.0, False
        while not done:
            action, _ = policy.predict(obs * scale, deterministic=deterministic)
            obs, reward, terminated, truncated, info = env.step(action)
            total, t = total + reward, t + 1
            dev, volt = dev + info["deviation"], volt + abs(info["voltage"])
            done = terminated or truncated
        rewards.append(total)
        lengths.append(t)
        devs.append(math.degrees(dev / t))
        volts.append(volt / t)
    r = np.asarray(rewards)
    return Evaluation(
        mean_reward=float(r.mean()),
        std_reward=float(r.std()),
        mean_deviation_deg=float(np.mean(devs)),
        mean_abs_voltage=float(np.mean(volts)),
        episode_rewards=r,
        episode_lengths=np.asarray(lengths),
        episode_deviation_deg=np.asarray(devs),
    )
