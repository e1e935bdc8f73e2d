"""Atomic writes, resumable orbax checkpoints, and the trained policies of a sweep.

* :func:`atomic_write_text`, :func:`atomic_savez`: write to a temporary file in the same
  directory, fsync, ``os.replace``: a reader sees the old file or the new one, never half.
* :class:`Checkpointer`: numbered orbax checkpoints ``step_NNNNNN/`` and a ``latest.json``
  pointer replaced atomically after orbax has committed the step; older steps are deleted only
  after that. An interrupted save leaves the previous checkpoint as the latest.
* :func:`save_policies` / :func:`load_policy`: the final policy parameters of every run of a
  sweep, with the formulation each arm was trained on (the hardware adapter needs its scaling).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

POLICIES_DIR = "policies"
POLICIES_INDEX = "policies.json"


def _atomic_write(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    _atomic_write(Path(path), text.encode())


def atomic_write_json(path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def atomic_savez(path, **arrays) -> None:
    """``np.savez`` to ``path`` atomically."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    _atomic_write(Path(path), buf.getvalue())


def _checkpointer():
    import orbax.checkpoint as ocp  # imported lazily: it is slow to import

    return ocp.StandardCheckpointer()


def _to_host(tree):
    return jax.tree.map(lambda x: np.asarray(x), tree)


class Checkpointer:
    """Numbered, atomically committed orbax checkpoints of one pytree in ``directory``."""

    def __init__(self, directory, keep: int = 1):
        self.directory = Path(directory)
        self.keep = keep

    @property
    def _pointer(self) -> Path:
        return self.directory / "latest.json"

    def latest(self) -> dict | None:
        """The metadata of the latest committed checkpoint (with its ``step``), or None."""
        if not self._pointer.is_file():
            return None
        return json.loads(self._pointer.read_text())

    def save(self, step: int, tree, meta: dict | None = None) -> None:
        """Save ``tree`` as checkpoint ``step`` and make it the latest, atomically."""
        target = self.directory / f"step_{step:06d}"
        if target.exists():  # a leftover of an interrupted save of this same step
            shutil.rmtree(target)
        ck = _checkpointer()
        ck.save(target.resolve(), _to_host(tree))
        ck.wait_until_finished()
        atomic_write_json(self._pointer, {**(meta or {}), "step": step, "path": target.name})
        for old in sorted(self.directory.glob("step_*"))[: -self.keep]:
            if old.name != target.name:
                shutil.rmtree(old, ignore_errors=True)

    def restore(self, like):
        """Restore the latest checkpoint into the structure of ``like``; ``(tree, meta)``."""
        meta = self.latest()
        if meta is None:
            raise FileNotFoundError(f"{self.directory}: no checkpoint to resume from")
        tree = _checkpointer().restore((self.directory / meta["path"]).resolve(), _to_host(like))
        return tree, meta


# --------------------------------------------------------------------------------------
# Trained policies
# --------------------------------------------------------------------------------------


def save_policies(out_dir, params, arms: list[str], arm_specs: dict[str, dict], n_seeds: int,
                  hidden) -> None:
    """Save stacked policy params ``[n_arms, n_seeds, ...]`` and an index under ``out_dir``.

    ``arm_specs[arm]`` is ``{"preset": str, "overrides": {...}}``: enough to rebuild the
    arm's :class:`aero_jax.env.EnvParams` with ``make_params``.
    """
    out_dir = Path(out_dir)
    ck_dir = out_dir / POLICIES_DIR
    tmp_dir = out_dir / (POLICIES_DIR + ".tmp")
    shutil.rmtree(tmp_dir, ignore_errors=True)
    ck = _checkpointer()
    ck.save(tmp_dir.resolve(), _to_host(params))
    ck.wait_until_finished()
    shutil.rmtree(ck_dir, ignore_errors=True)
    os.replace(tmp_dir, ck_dir)
    atomic_write_json(out_dir / POLICIES_INDEX, {
        "arms": list(arms), "seeds": int(n_seeds), "hidden": list(hidden),
        "specs": {a: arm_specs[a] for a in arms},
    })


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
    naming the valid arms or seeds.
    """
    from aero_jax.task import env as env_lib  # local: env imports this package's config

    path = Path(path)
    index_file = path / POLICIES_INDEX
    if not index_file.is_file():
        raise FileNotFoundError(f"{path}: no {POLICIES_INDEX}; is this a sweep output directory?")
    index = json.loads(index_file.read_text())
    if arm not in index["arms"]:
        raise ValueError(f"{index_file}: unknown arm {arm!r}; valid arms: {', '.join(index['arms'])}")
    if not 0 <= seed < index["seeds"]:
        raise ValueError(f"{index_file}: seed {seed} out of range; valid seeds: 0..{index['seeds'] - 1}")
    stacked = _checkpointer().restore((path / POLICIES_DIR).resolve())
    a = index["arms"].index(arm)
    params = jax.tree.map(lambda x: np.asarray(x[a, seed]), stacked)
    spec = index["specs"][arm]
    env_params = env_lib.make_params(spec["preset"], where=str(index_file), **spec.get("overrides", {}))
    return LoadedPolicy(params=params, env_params=env_params, arm=arm, seed=seed,
                        hidden=tuple(index["hidden"]))
