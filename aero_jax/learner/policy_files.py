"""A sweep's trained policies on disk: ``policies/`` (orbax, with a checksum manifest) and
their index ``policies.json``, and :func:`load_policy` to read one run's policy back as a
:class:`LoadedPolicy` you can use::

    from aero_jax.learner.policy_files import load_policy
    policy = load_policy("results/reference/ablations", "new_setting", 0)
    volts = policy.act([theta, theta - theta_prev, r])      # [rad, rad per step, rad] -> V
    action, _ = policy.predict(obs, deterministic=True)     # SB3's signature, action units

``policies.json`` records the arms, seeds, network widths and every arm's preset and overrides
(enough to rebuild its :class:`aero_jax.env.EnvParams`), the sha256 of ``policies/``'s
checksum manifest, and its own sha256; both are verified on load.

:class:`DeployedMap` is the whole deployed function from the raw observation to the applied
voltage (observation scaling, the actor's tanh MLP, action unscaling and clip) in float32
numpy, as the environment computes it (``aero_jax.task.formulation.observe`` and
``action_to_voltage``, ``aero_jax.learner.networks.action_mean``); ``aero_jax.export`` writes
it as ONNX, C or npz.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import jax
import numpy as np

from aero_jax.store.checkpointer import (
    CHECKSUMS,
    MANIFEST_KEY,
    CheckpointError,
    canonical,
    json_normal,
    old_format,
    orbax_restore,
    orbax_save,
    read_json_file,
    sha256_bytes,
    verify_checksums,
    write_checksums,
)
from aero_jax.store.files import atomic_write_json, fsync_dir
from aero_jax.task import env as env_lib
from aero_jax.task import evaluation

POLICIES_DIR = "policies"
POLICIES_INDEX = "policies.json"
STAGING_DIR = POLICIES_DIR + ".tmp"
"""Where :func:`save_policies` writes before the rename (a killed save leaves it behind)."""
_INDEX_SELF_KEY = "index_sha256"  # in policies.json: sha256 of its other fields


def save_policies(
    out_dir, params, arms: list[str], arm_specs: dict[str, dict], n_seeds: int, hidden, writer: bool = True
) -> None:
    """Save stacked policy params ``[n_arms, n_seeds, ...]`` and an index under ``out_dir``.

    ``arm_specs[arm]`` is ``{"preset": str, "overrides": {...}}``: enough to rebuild the
    arm's :class:`aero_jax.env.EnvParams` with ``make_params``. ``policies/`` gets a checksum
    manifest; ``policies.json`` records its sha256 and its own. With several processes every
    process calls this; only the ``writer`` does more than orbax's collective save
    (as in :meth:`Checkpointer.save`).
    """
    out_dir = Path(out_dir)
    ck_dir = out_dir / POLICIES_DIR
    tmp_dir = out_dir / STAGING_DIR
    if writer:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    orbax_save(tmp_dir, params)
    if not writer:
        return
    manifest_sha = write_checksums(tmp_dir)
    shutil.rmtree(ck_dir, ignore_errors=True)
    os.replace(tmp_dir, ck_dir)
    fsync_dir(out_dir)
    index = json_normal(
        {
            "arms": list(arms),
            "seeds": int(n_seeds),
            "hidden": list(hidden),
            "specs": {a: arm_specs[a] for a in arms},
            MANIFEST_KEY: manifest_sha,
        }
    )
    index[_INDEX_SELF_KEY] = sha256_bytes(canonical(index))
    atomic_write_json(out_dir / POLICIES_INDEX, index)


def _read_index(path: Path) -> dict:
    """``policies.json`` parsed and checked (with its integrity keys); CheckpointError if bad."""
    index_file = path / POLICIES_INDEX
    if not index_file.is_file():
        raise FileNotFoundError(f"{path}: no {POLICIES_INDEX}; is this a sweep output directory?")
    index, _ = read_json_file(index_file, "the policy index")
    if not isinstance(index, dict):
        raise CheckpointError(
            f"{index_file}: holds a JSON {type(index).__name__}, not an object; the index is corrupted"
        )
    if _INDEX_SELF_KEY in index:
        rest = {k: v for k, v in index.items() if k != _INDEX_SELF_KEY}
        if sha256_bytes(canonical(rest)) != index[_INDEX_SELF_KEY]:
            raise CheckpointError(f"{index_file}: content differs from its recorded sha256; it was edited or corrupted")
    elif MANIFEST_KEY not in index and not (path / POLICIES_DIR / CHECKSUMS).exists():
        raise CheckpointError(old_format(index_file, "a policy index"))
    else:
        raise CheckpointError(
            f"{index_file}: lacks its '{_INDEX_SELF_KEY}' although the policies have checksums; the index was edited"
        )
    arms, seeds, specs = index.get("arms"), index.get("seeds"), index.get("specs")
    if not (
        isinstance(arms, list)
        and all(isinstance(a, str) for a in arms)
        and isinstance(seeds, int)
        and isinstance(specs, dict)
        and all(a in specs for a in arms)
        and isinstance(index.get("hidden"), list)
    ):
        raise CheckpointError(
            f"{index_file}: lacks 'arms', 'seeds', 'hidden' or 'specs' of every arm; the index is corrupted"
        )
    return index


def read_policies_index(path) -> dict:
    """The checked ``policies.json`` of the sweep output ``path`` (``arms``, ``seeds``, ``hidden``,
    ``specs``). Raises ``FileNotFoundError`` if absent, :class:`CheckpointError` if damaged."""
    index = _read_index(Path(path))
    return {k: v for k, v in index.items() if k not in (MANIFEST_KEY, _INDEX_SELF_KEY)}


OBS_LAYOUT = ("theta [rad]", "theta - theta_prev [rad per step]", "r [rad]")
"""The raw observation: the pitch, its change over the last 0.1 s step and the target."""


def _as_obs(obs) -> tuple[np.ndarray, bool]:
    """``(obs [N, 3] float32, single)``; ValueError for another shape."""
    x = np.asarray(obs, np.float32)
    if x.ndim not in (1, 2) or x.shape[-1] != 3:
        raise ValueError(
            f"observation of shape {x.shape}: expected [3] or [N, 3] = (theta [rad], "
            f"theta - theta_prev [rad per step], r [rad])"
        )
    return x.reshape(-1, 3), x.ndim == 1


NON_FINITE_VOLTS = 0.0
"""What every deployed form of a policy (``act``, ``predict``, the ONNX, npz and C exports) gives
for an observation with a NaN or infinite entry: 0 V, the safe output for a device loop (a
broken encoder reading must not drive the rotors; the tanh network would give NaN volts for a
NaN and up to +-24 V for an infinity)."""


def finite_rows(obs) -> np.ndarray:
    """``[N]`` (or ``()``): whether every entry of each observation row of ``obs [..., 3]`` is finite."""
    return np.asarray(np.isfinite(np.asarray(obs, np.float32)).all(axis=-1))


@dataclass(frozen=True, eq=False)
class DeployedMap:
    """The deployed policy, raw observation -> volts, as the environment computes it (float32)::

        x     = obs / obs_scale                      # formulation.observe's scaling (1 when off)
        h_i   = tanh(h_{i-1} @ kernel_i + bias_i)    # the actor's hidden layers, h_0 = x
        mean  = h_n @ kernel_head + bias_head        # networks.action_mean, action units
        volts = clip(mean, -action_bound, action_bound) * action_gain   # action_to_voltage

    ``action_bound`` is 1 and ``action_gain`` ``max_voltage`` when the formulation normalizes
    actions, else ``max_voltage`` and 1: volts lie in +-``max_voltage`` (24 V, the amplifier).
    """

    obs_scale: np.ndarray
    """``[3]`` divisors of (theta, theta - theta_prev, r): (pitch_scale, velocity_scale,
    pitch_scale) under observation normalization, else ones."""
    layers: tuple
    """``((kernel [n_in, n_out], bias [n_out]), ...)`` float32, tanh after all but the last."""
    action_bound: np.float32
    action_gain: np.float32
    max_voltage: float
    normalize_observation: bool
    normalize_action: bool

    @classmethod
    def of(cls, params: dict, env_params) -> "DeployedMap":
        """The map of a params dict (``{"actor": {"Dense_0": {"kernel", "bias"}, ...}, ...}``)
        on the formulation of ``env_params`` (an :class:`aero_jax.env.EnvParams`)."""
        f = env_params.formulation
        norm_obs, norm_act = bool(f.normalize_observation), bool(f.normalize_action)
        actor = params["actor"]
        names = [f"Dense_{i}" for i in range(len(actor))]
        if sorted(actor) != sorted(names):
            raise ValueError(f"policy params: expected actor layers {names}, got {sorted(actor)}")
        layers = tuple(
            (np.asarray(actor[k]["kernel"], np.float32), np.asarray(actor[k]["bias"], np.float32)) for k in names
        )
        width = 3
        for i, (kernel, bias) in enumerate(layers):
            if kernel.ndim != 2 or kernel.shape[0] != width or bias.shape != kernel.shape[1:]:
                raise ValueError(
                    f"policy params: actor Dense_{i} has kernel {kernel.shape} and bias "
                    f"{bias.shape}; expected [{width}, n] and [n]"
                )
            width = kernel.shape[1]
        if width != 1:
            raise ValueError(f"policy params: the actor's head has {width} outputs; the voltage is one")
        angle = float(f.pitch_scale) if norm_obs else 1.0
        omega = float(f.velocity_scale) if norm_obs else 1.0
        max_v = float(f.max_voltage)
        return cls(
            obs_scale=np.asarray([angle, omega, angle], np.float32),
            layers=layers,
            action_bound=np.float32(1.0 if norm_act else max_v),
            action_gain=np.float32(max_v if norm_act else 1.0),
            max_voltage=max_v,
            normalize_observation=norm_obs,
            normalize_action=norm_act,
        )

    @property
    def hidden(self) -> tuple:
        return tuple(int(k.shape[1]) for k, _ in self.layers[:-1])

    def mean(self, obs) -> np.ndarray:
        """The actor's Gaussian mean ``[N, 1]`` in action units for raw ``obs [N, 3]``."""
        x = np.asarray(obs, np.float32) / self.obs_scale
        for i, (kernel, bias) in enumerate(self.layers):
            x = x @ kernel + bias
            if i < len(self.layers) - 1:
                x = np.tanh(x)
        return x

    def clip(self, action) -> np.ndarray:
        """An action clipped to the action Box (+-``action_bound``, action units)."""
        return np.clip(np.asarray(action, np.float32), -self.action_bound, self.action_bound)

    def to_volts(self, action) -> np.ndarray:
        """``action_to_voltage``: clip to the Box, times ``action_gain`` [V]."""
        return self.clip(action) * self.action_gain

    def __call__(self, obs) -> np.ndarray:
        """Volts ``[N]`` for raw observations ``[N, 3]``; 0 V for an observation with a NaN or
        infinite entry (:data:`NON_FINITE_VOLTS`, the same in every export format)."""
        obs = np.asarray(obs, np.float32)
        with np.errstate(invalid="ignore", over="ignore"):  # those rows are replaced below
            volts = self.to_volts(self.mean(obs))[..., 0]
        return np.where(finite_rows(obs), volts, np.float32(NON_FINITE_VOLTS))


@dataclass(frozen=True)
class LoadedPolicy:
    """One run's trained policy: numpy params, the evaluation's environment and the training's.

    :meth:`act` gives volts, :meth:`predict` SB3's ``(action, state)``; both take one raw
    observation ``[3]`` = (theta [rad], theta - theta_prev [rad per step], r [rad]) or a batch
    ``[N, 3]`` and apply the arm's observation scaling themselves.
    """

    params: dict
    """``{"actor", "critic", "log_std"}`` as numpy arrays (see ``aero_jax.learner.networks``)."""
    env_params: Any
    """The arm's evaluation environment (:func:`aero_jax.task.evaluation.eval_params`: the
    fixed profile from 0 deg, 800 steps, no action penalty, the arm's own observation and
    action scaling and plant): what the sweep's evaluations ran on."""
    arm: str
    seed: int
    hidden: tuple
    train_env_params: Any = None
    """The arm's training environment (its preset and overrides as trained: for the New
    setting random targets and the 1,000,000-step horizon)."""

    @cached_property
    def deployed(self) -> DeployedMap:
        """The deployed map raw observation -> volts (what ``aero_jax.export`` writes)."""
        return DeployedMap.of(self.params, self.env_params)

    def act(self, obs) -> np.ndarray:
        """The deterministic voltage [V] for raw observation(s): shape ``()`` for ``obs [3]``,
        ``[N]`` for ``[N, 3]``.

        The actor's mean (SB3's ``deterministic=True``), unscaled to volts when the arm
        normalizes actions and clipped to +-``max_voltage``, exactly as the evaluation applies
        it; float32 numpy, no JAX. An observation with a NaN or infinite entry gives 0 V
        (:data:`NON_FINITE_VOLTS`), as every export format does.
        """
        x, single = _as_obs(obs)
        volts = self.deployed(x)
        return volts[0] if single else volts

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's ``predict``: ``(action, state)``, the action in the env's action units (what
        ``env.step`` takes: [-1, 1] when the arm normalizes actions, else volts), clipped to the
        action Box as SB3 clips it; shape ``[1]`` for ``observation [3]``, ``[N, 1]`` for
        ``[N, 3]``.

        ``deterministic=True`` (the default here; SB3's is False) gives the Gaussian's mean;
        False draws ``mean + exp(log_std) * eps`` from this policy's numpy generator (seeded
        with the run's seed, reseeded by :meth:`set_random_seed`). ``state`` is returned as
        given and ``episode_start`` is ignored: the policy has no memory (as SB3's MLP policy).
        """
        x, single = _as_obs(observation)
        with np.errstate(invalid="ignore", over="ignore"):  # non-finite rows are replaced below
            mean = self.deployed.mean(x)
        if deterministic:
            action = mean
        else:
            std = np.exp(np.asarray(self.params["log_std"], np.float32))
            action = mean + std * self._rng.standard_normal(mean.shape, dtype=np.float32)
        action = np.where(finite_rows(x)[:, None], self.deployed.clip(action), np.float32(NON_FINITE_VOLTS))
        return (action[0] if single else action), state

    def set_random_seed(self, seed: int) -> None:
        """Reseed the generator of ``predict(..., deterministic=False)`` (SB3's name)."""
        self.__dict__["_rng"] = np.random.default_rng(seed)

    @cached_property
    def _rng(self) -> np.random.Generator:
        return np.random.default_rng(self.seed)


def load_policy(path, arm: str, seed: int) -> LoadedPolicy:
    """Load the final policy of run (``arm``, ``seed``) of the sweep saved in ``path``.

    ``path`` is a sweep's output directory (holding ``policies.json``). The policy's
    ``env_params`` are the evaluation's (800 steps on the fixed profile), ``train_env_params``
    the arm's training environment. Raises ``ValueError``
    naming the valid arms or seeds, :class:`CheckpointError` (a ``ValueError``) when
    ``policies.json`` or ``policies/`` is damaged or fails its checksums.
    """
    path = Path(path)
    index_file = path / POLICIES_INDEX
    index = _read_index(path)
    if arm not in index["arms"]:
        raise ValueError(f"{index_file}: unknown arm {arm!r}; valid arms: {', '.join(index['arms'])}")
    if not 0 <= seed < index["seeds"]:
        raise ValueError(f"{index_file}: seed {seed} out of range; valid seeds: 0..{index['seeds'] - 1}")
    stacked = _restore_checked(path, index)
    a = index["arms"].index(arm)
    params = jax.tree.map(lambda x: np.asarray(x[a, seed]), stacked)
    train_params = arm_train_params(index, arm, index_file)
    return LoadedPolicy(
        params=params,
        env_params=evaluation.eval_params(train_params),
        arm=arm,
        seed=seed,
        hidden=tuple(index["hidden"]),
        train_env_params=train_params,
    )


def load_all_policies(path) -> tuple[dict, dict]:
    """Every final policy of the sweep saved in ``path``: ``(params [n_arms, n_seeds, ...],
    index)`` (``index`` as :func:`read_policies_index`), checksums verified. Raises as
    :func:`load_policy`."""
    path = Path(path)
    index = _read_index(path)
    stacked = jax.tree.map(np.asarray, _restore_checked(path, index))
    return stacked, {k: v for k, v in index.items() if k not in (MANIFEST_KEY, _INDEX_SELF_KEY)}


def arm_train_params(index: dict, arm: str, where) -> Any:
    """The training :class:`aero_jax.env.EnvParams` of ``arm`` rebuilt from a policy index
    (its preset, overrides and plant ranges)."""
    spec = index["specs"][arm]
    return env_lib.make_params(
        spec["preset"], where=f"{where}: specs.{arm}", randomize=spec.get("randomize"), **spec.get("overrides", {})
    )


def _restore_checked(path: Path, index: dict):
    """``policies/`` restored after its checksums were verified against the index."""
    if MANIFEST_KEY not in index:
        raise CheckpointError(f"{path / POLICIES_INDEX}: lacks '{MANIFEST_KEY}'; the index was edited")
    ck_dir = path / POLICIES_DIR
    verify_checksums(ck_dir, index[MANIFEST_KEY])
    return orbax_restore(ck_dir)


def upgrade_policies(path) -> bool:
    """Give the policies of a sweep written by an older aero_jax (``policies.json`` without
    hashes, ``policies/`` without a checksum manifest) today's integrity records, leaving
    orbax's files as they are; True if it did. ``policies/`` must still be readable by orbax."""
    path = Path(path)
    index_file = path / POLICIES_INDEX
    index, _ = read_json_file(index_file, "the policy index")
    if not isinstance(index, dict) or _INDEX_SELF_KEY in index or MANIFEST_KEY in index:
        return False
    ck_dir = path / POLICIES_DIR
    orbax_restore(ck_dir)  # refuse to bless what orbax cannot read
    index = {**json_normal(index), MANIFEST_KEY: write_checksums(ck_dir)}
    index[_INDEX_SELF_KEY] = sha256_bytes(canonical(index))
    atomic_write_json(index_file, index)
    _read_index(path)  # what was written reads back
    return True
