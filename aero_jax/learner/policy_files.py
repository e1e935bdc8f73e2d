"""A sweep's trained policies on disk: ``policies/`` (orbax, with a checksum manifest) and
their index ``policies.json``, and :func:`load_policy` to read one run's policy back.

``policies.json`` records the arms, seeds, network widths and every arm's preset and overrides
(enough to rebuild its :class:`aero_jax.env.EnvParams`), the sha256 of ``policies/``'s
checksum manifest, and its own sha256; both are verified on load.
"""

from __future__ import annotations

import os
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from aero_jax.store.checkpointer import (CHECKSUMS, MANIFEST_KEY, CheckpointError, CheckpointWarning, canonical,
                                         json_normal, orbax_checkpointer, orbax_restore, read_json_file,
                                         sha256_bytes, to_host, verify_checksums, write_checksums)
from aero_jax.store.files import atomic_write_json, fsync_dir
from aero_jax.task import env as env_lib

POLICIES_DIR = "policies"
POLICIES_INDEX = "policies.json"
STAGING_DIR = POLICIES_DIR + ".tmp"
"""Where :func:`save_policies` writes before the rename (a killed save leaves it behind)."""
_INDEX_SELF_KEY = "index_sha256"    # in policies.json: sha256 of its other fields


def save_policies(out_dir, params, arms: list[str], arm_specs: dict[str, dict], n_seeds: int,
                  hidden, writer: bool = True) -> None:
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
    ck = orbax_checkpointer()
    ck.save(tmp_dir.resolve(), to_host(params))
    ck.wait_until_finished()
    if not writer:
        return
    manifest_sha = write_checksums(tmp_dir)
    shutil.rmtree(ck_dir, ignore_errors=True)
    os.replace(tmp_dir, ck_dir)
    fsync_dir(out_dir)
    index = json_normal({
        "arms": list(arms), "seeds": int(n_seeds), "hidden": list(hidden),
        "specs": {a: arm_specs[a] for a in arms}, MANIFEST_KEY: manifest_sha,
    })
    index[_INDEX_SELF_KEY] = sha256_bytes(canonical(index))
    atomic_write_json(out_dir / POLICIES_INDEX, index)


def _read_index(path: Path) -> dict:
    """``policies.json`` parsed and checked (with its integrity keys); CheckpointError if bad."""
    index_file = path / POLICIES_INDEX
    if not index_file.is_file():
        raise FileNotFoundError(f"{path}: no {POLICIES_INDEX}; is this a sweep output directory?")
    index, _ = read_json_file(index_file, "the policy index")
    if not isinstance(index, dict):
        raise CheckpointError(f"{index_file}: holds a JSON {type(index).__name__}, not an object; "
                              f"the index is corrupted")
    if _INDEX_SELF_KEY in index:
        rest = {k: v for k, v in index.items() if k != _INDEX_SELF_KEY}
        if sha256_bytes(canonical(rest)) != index[_INDEX_SELF_KEY]:
            raise CheckpointError(f"{index_file}: content differs from its recorded sha256; it was "
                                  f"edited or corrupted")
    elif MANIFEST_KEY in index or (path / POLICIES_DIR / CHECKSUMS).exists():
        raise CheckpointError(f"{index_file}: lacks its '{_INDEX_SELF_KEY}' although the policies "
                              f"have checksums; the index was edited")
    arms, seeds, specs = index.get("arms"), index.get("seeds"), index.get("specs")
    if not (isinstance(arms, list) and all(isinstance(a, str) for a in arms) and isinstance(seeds, int)
            and isinstance(specs, dict) and all(a in specs for a in arms)
            and isinstance(index.get("hidden"), list)):
        raise CheckpointError(f"{index_file}: lacks 'arms', 'seeds', 'hidden' or 'specs' of every "
                              f"arm; the index is corrupted")
    return index


def read_policies_index(path) -> dict:
    """The checked ``policies.json`` of the sweep output ``path`` (``arms``, ``seeds``, ``hidden``,
    ``specs``). Raises ``FileNotFoundError`` if absent, :class:`CheckpointError` if damaged."""
    index = _read_index(Path(path))
    return {k: v for k, v in index.items() if k not in (MANIFEST_KEY, _INDEX_SELF_KEY)}


@dataclass(frozen=True)
class LoadedPolicy:
    """One run's trained policy: numpy params and the environment it was trained on."""

    params: dict
    """``{"actor", "critic", "log_std"}`` as numpy arrays (see ``aero_jax.learner.networks``)."""
    env_params: Any
    """The arm's :class:`aero_jax.env.EnvParams` (observation and action scaling)."""
    arm: str
    seed: int
    hidden: tuple


def load_policy(path, arm: str, seed: int) -> LoadedPolicy:
    """Load the final policy of run (``arm``, ``seed``) of the sweep saved in ``path``.

    ``path`` is a sweep's output directory (holding ``policies.json``). Raises ``ValueError``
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
    ck_dir = path / POLICIES_DIR
    if MANIFEST_KEY in index:
        verify_checksums(ck_dir, index[MANIFEST_KEY])
    elif not ck_dir.is_dir():
        raise CheckpointError(f"{ck_dir}: missing; {index_file.name} has no policies to load")
    else:
        warnings.warn(CheckpointWarning(f"{ck_dir}: written without checksums (an older aero_jax); "
                                        f"loaded unverified"), stacklevel=2)
    stacked = orbax_restore(ck_dir)
    a = index["arms"].index(arm)
    params = jax.tree.map(lambda x: np.asarray(x[a, seed]), stacked)
    spec = index["specs"][arm]
    env_params = env_lib.make_params(spec["preset"], where=str(index_file), **spec.get("overrides", {}))
    return LoadedPolicy(params=params, env_params=env_params, arm=arm, seed=seed,
                        hidden=tuple(index["hidden"]))
