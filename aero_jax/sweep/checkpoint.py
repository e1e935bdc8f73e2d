"""Atomic writes, verified resumable orbax checkpoints, and the trained policies of a sweep.

* :func:`atomic_write_text`, :func:`atomic_write_json`, :func:`atomic_savez`: write to a
  temporary file in the same directory, fsync, give it the mode the user's umask asks for
  (normally ``0644``), ``os.replace``, fsync the directory: a reader sees the old file or the
  new one, never half. :func:`remove_stale_temps` deletes what a killed write left behind.
* :class:`Checkpointer`: numbered orbax checkpoints ``step_NNNNNN/`` and a ``latest.json``
  pointer. After orbax has committed a step, a checksum manifest ``checksums.json`` (the size
  and sha256 of every file of the step, and the step's metadata) is written into the step,
  then ``latest.json`` (the metadata, the manifest's sha256 and its own sha256) replaces the
  old pointer. Older steps are deleted only after that, keeping the newest ``keep`` (default
  2: the previous step survives as a fallback). :meth:`Checkpointer.restore` verifies the
  pointer, the manifest and every file before orbax reads anything; any mismatch raises
  :class:`CheckpointError` naming the file and the problem.
* :func:`save_policies` / :func:`load_policy`: the final policy parameters of every run of a
  sweep (``policies/``, with its own ``checksums.json``) and their index ``policies.json``
  (with the manifest's sha256 and its own), verified the same way on load.

Fallback (the design asked for by issue 17): ``restore(like)`` refuses a damaged newest step;
if an older step is intact, the error says so (and carries its name in
:attr:`CheckpointError.fallback`). ``restore(like, fallback=True)`` resumes from the newest
intact step instead, issues a :class:`CheckpointWarning` and marks the returned metadata with
``"fallback_from"`` (the one-line reason the newer step was refused). The metadata returned is
always the restored step's own (from its manifest), so ``group``/``chunk`` match the tree.

Checkpoints written before checksums existed (no hashes in ``latest.json`` and no manifest in
the step) are restored with a :class:`CheckpointWarning` saying they are unverified.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

POLICIES_DIR = "policies"
POLICIES_INDEX = "policies.json"
CHECKSUMS = "checksums.json"
"""The checksum manifest inside a step directory and inside ``policies/``."""
POINTER = "latest.json"
CHECKSUMS_FORMAT = "aero_jax-checksums-1"
_MANIFEST_KEY = "checksums_sha256"  # in latest.json / policies.json: sha256 of the manifest
_SELF_KEY = "pointer_sha256"        # in latest.json: sha256 of its other fields
_INDEX_SELF_KEY = "index_sha256"    # in policies.json: sha256 of its other fields
_STEP_RE = re.compile(r"^step_(\d+)$")
# tempfile.mkstemp names: prefix + 8 characters of "abcdefghijklmnopqrstuvwxyz0123456789_"
_TEMP_RE = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")
_ORBAX_TEMP = ".orbax-checkpoint-tmp"


class CheckpointError(ValueError):
    """A checkpoint or policy file is missing, malformed or fails its checksum.

    The message is one line naming the file and the problem. ``fallback`` is the name of the
    newest older intact step (``restore(..., fallback=True)`` resumes from it), or None.
    """

    def __init__(self, message: str, fallback: str | None = None):
        super().__init__(message)
        self.fallback = fallback


class CheckpointWarning(UserWarning):
    """Restored something other than a verified newest checkpoint (fallback or legacy)."""


# --------------------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------------------


def current_umask() -> int:
    """The process umask, read without changing it where possible.

    Linux reports it in ``/proc/self/status`` (no race with other threads). Elsewhere it is
    read with ``os.umask(0); os.umask(old)``, which for an instant leaves umask 0 for any other
    thread creating a file; acceptable here (the sweep writes from one thread).
    """
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0)
    os.umask(old)
    return old


def _fsync_dir(directory: Path) -> None:
    """Make a rename/creation in ``directory`` durable (no-op where directories can't be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a same-directory temp file and ``os.replace``.

    ``mkstemp`` creates the temp file ``0600``; it is chmod-ed to ``0o666 & ~umask`` before the
    rename so the result has the mode an ordinary ``open(path, "w")`` would give.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fchmod(fh.fileno(), 0o666 & ~current_umask())
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    _atomic_write(Path(path), text.encode())


def atomic_write_json(path, obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON to ``path`` atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def atomic_savez(path, **arrays) -> None:
    """``np.savez`` to ``path`` atomically."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    _atomic_write(Path(path), buf.getvalue())


def remove_stale_temps(directory) -> list[Path]:
    """Delete what killed writes left under ``directory`` (recursively); the removed paths.

    Removes ``.NAME.XXXXXXXX.tmp`` files of :func:`_atomic_write`, ``policies.tmp/`` of
    :func:`save_policies` and orbax's ``*.orbax-checkpoint-tmp-*`` directories. Call it only
    while holding the directory's :class:`aero_jax.sweep.lock.OutputLock`: a concurrent
    writer's temp files look exactly like stale ones.
    """
    directory = Path(directory)
    removed: list[Path] = []
    if not directory.is_dir():
        return removed
    for root, dirs, files in os.walk(directory):
        root_p = Path(root)
        for name in files:
            if _TEMP_RE.match(name):
                (root_p / name).unlink(missing_ok=True)
                removed.append(root_p / name)
        for name in list(dirs):
            if name == POLICIES_DIR + ".tmp" or _ORBAX_TEMP in name:
                shutil.rmtree(root_p / name, ignore_errors=True)
                removed.append(root_p / name)
                dirs.remove(name)  # don't walk into what was just deleted
    return sorted(removed)


# --------------------------------------------------------------------------------------
# Checksums
# --------------------------------------------------------------------------------------


def _canonical(obj) -> bytes:
    """The bytes hashed for a JSON object: key-sorted, compact, ASCII."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def _json_normal(obj):
    """``obj`` as it reads back from JSON (numpy scalars etc. via ``str``), so hashes agree."""
    return json.loads(json.dumps(obj, default=str))


def _sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _sha256_file(path: Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def _data_files(directory: Path) -> list[str]:
    """Relative POSIX paths of every file under ``directory`` except the manifest itself."""
    out = []
    for p in directory.rglob("*"):
        rel = p.relative_to(directory).as_posix()
        if rel != CHECKSUMS and (p.is_file() or p.is_symlink()):
            out.append(rel)
    return sorted(out)


def write_checksums(directory, meta: dict | None = None) -> str:
    """Write ``directory/checksums.json`` (size + sha256 of every file, and ``meta``); its sha256."""
    directory = Path(directory)
    files = {rel: {"size": (directory / rel).stat().st_size, "sha256": _sha256_file(directory / rel)}
             for rel in _data_files(directory)}
    manifest = {"format": CHECKSUMS_FORMAT, "files": files}
    if meta is not None:
        manifest["meta"] = meta
    data = (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()
    _atomic_write(directory / CHECKSUMS, data)
    return _sha256_bytes(data)


def _read_json_file(path: Path, what: str):
    """Parse a JSON file; an unreadable, empty, non-UTF-8 or non-JSON file is a CheckpointError."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing ({what})") from None
    except OSError as err:
        raise CheckpointError(f"{path}: cannot be read ({err.strerror})") from None
    return _parse_json_bytes(path, data, what), data


def _parse_json_bytes(path: Path, data: bytes, what: str):
    if not data.strip():
        raise CheckpointError(f"{path}: empty ({what}); it was truncated or never written")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise CheckpointError(f"{path}: not UTF-8 text (byte {err.start}); the file is corrupted") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{path}: not valid JSON ({err.msg} at line {err.lineno} column "
                              f"{err.colno}); the file is corrupted or was edited") from None


def verify_checksums(directory, expected_sha256: str | None = None) -> dict | None:
    """Check every file of ``directory`` against its ``checksums.json``; the manifest's meta.

    ``expected_sha256`` is the manifest's hash recorded by the pointer (``latest.json`` or
    ``policies.json``). Raises :class:`CheckpointError` on the first problem: no or malformed
    manifest, a manifest that is not the recorded one, a missing, extra, resized or changed file.
    """
    directory = Path(directory)
    mpath = directory / CHECKSUMS
    if not directory.is_dir():
        raise CheckpointError(f"{directory}: missing; the checkpoint it should hold was deleted")
    manifest, data = _read_json_file(mpath, "the checksum manifest")
    if expected_sha256 is not None and _sha256_bytes(data) != expected_sha256:
        raise CheckpointError(f"{mpath}: its sha256 differs from the one recorded for it; the "
                              f"manifest was corrupted or replaced")
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict) or manifest.get("format") != CHECKSUMS_FORMAT:
        raise CheckpointError(f"{mpath}: not an {CHECKSUMS_FORMAT} manifest (no 'files' object)")
    present = set(_data_files(directory))
    missing, extra = sorted(set(files) - present), sorted(present - set(files))
    if missing:
        raise CheckpointError(f"{directory / missing[0]}: missing (listed in {mpath.name}); the "
                              f"checkpoint is incomplete")
    if extra:
        raise CheckpointError(f"{directory / extra[0]}: unexpected file, not in {mpath.name}; the "
                              f"checkpoint was altered")
    for rel in sorted(files):
        entry, path = files[rel], directory / rel
        if not isinstance(entry, dict) or "size" not in entry or "sha256" not in entry:
            raise CheckpointError(f"{mpath}: malformed entry for {rel!r}")
        size = path.stat().st_size
        if size != entry["size"]:
            raise CheckpointError(f"{path}: {size} bytes, {entry['size']} expected; the file was "
                                  f"truncated or overwritten")
        if _sha256_file(path) != entry["sha256"]:
            raise CheckpointError(f"{path}: sha256 differs from {mpath.name}; the file is corrupted")
    meta = manifest.get("meta")
    return meta if isinstance(meta, dict) else None


def _orbax_restore(directory: Path, like=None):
    """orbax restore; any failure of orbax becomes a CheckpointError naming the step and cause."""
    args = (directory.resolve(),) if like is None else (directory.resolve(), _to_host(like))
    try:
        return _checkpointer().restore(*args)
    except Exception as err:  # orbax/tensorstore raise many types; all mean "unreadable"
        cause = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise CheckpointError(f"{directory}: orbax could not restore it ({type(err).__name__}: "
                              f"{cause[:300]})") from err


def _checkpointer():
    import orbax.checkpoint as ocp  # imported lazily: it is slow to import

    return ocp.StandardCheckpointer()


def _to_host(tree):
    return jax.tree.map(lambda x: np.asarray(x), tree)


# --------------------------------------------------------------------------------------
# Checkpointer
# --------------------------------------------------------------------------------------


def _step_number(p: Path) -> int | None:
    m = _STEP_RE.match(p.name)
    return int(m.group(1)) if m and p.is_dir() else None


class Checkpointer:
    """Numbered, atomically committed, checksum-verified orbax checkpoints in ``directory``.

    ``keep`` is how many committed steps survive a save (the newest is the one ``latest.json``
    points at; the others are fallbacks for :meth:`restore`).
    """

    def __init__(self, directory, keep: int = 2):
        if keep < 1:
            raise ValueError(f"Checkpointer({directory}): keep={keep}; keep at least 1 step")
        self.directory = Path(directory)
        self.keep = keep

    @property
    def _pointer(self) -> Path:
        return self.directory / POINTER

    def _steps(self) -> list[tuple[int, Path]]:
        """``(number, dir)`` of every step directory, oldest first."""
        if not self.directory.is_dir():
            return []
        found = [(_step_number(p), p) for p in self.directory.iterdir()]
        return sorted((n, p) for n, p in found if n is not None)

    # ---- the pointer -------------------------------------------------------------------

    def _read_pointer(self) -> dict | None:
        """The parsed, self-consistent ``latest.json`` (with its integrity keys), or None."""
        path = self._pointer
        if not path.exists():
            return None
        pointer, _ = _read_json_file(path, "the checkpoint pointer")
        if not isinstance(pointer, dict):
            raise CheckpointError(f"{path}: holds a JSON {type(pointer).__name__}, not an object; "
                                  f"the pointer is corrupted")
        name = pointer.get("path")
        if not isinstance(name, str) or not _STEP_RE.match(name):
            what = "has no 'path'" if "path" not in pointer else f"has 'path' {name!r}, not step_NNNNNN"
            raise CheckpointError(f"{path}: {what}; the pointer is corrupted")
        if not isinstance(pointer.get("step"), int) or int(_STEP_RE.match(name).group(1)) != pointer["step"]:
            raise CheckpointError(f"{path}: 'step' {pointer.get('step')!r} does not match 'path' {name!r}")
        if _SELF_KEY in pointer:
            recorded = pointer[_SELF_KEY]
            rest = {k: v for k, v in pointer.items() if k != _SELF_KEY}
            if _sha256_bytes(_canonical(rest)) != recorded:
                raise CheckpointError(f"{path}: content differs from its recorded sha256 "
                                      f"({self._edited_fields(rest)}); it was edited or corrupted")
            if _MANIFEST_KEY not in pointer:
                raise CheckpointError(f"{path}: lacks '{_MANIFEST_KEY}'; the pointer was edited")
        elif _MANIFEST_KEY in pointer or (self.directory / name / CHECKSUMS).exists():
            raise CheckpointError(f"{path}: lacks its '{_SELF_KEY}' although the checkpoint has "
                                  f"checksums; the pointer was edited")
        if not (self.directory / name).is_dir():
            raise CheckpointError(f"{path}: points at {name}, which does not exist in {self.directory}")
        return pointer

    def _edited_fields(self, pointer: dict) -> str:
        """Which pointer fields differ from the step's own record, for the error message."""
        try:
            manifest = json.loads((self.directory / pointer["path"] / CHECKSUMS).read_text())
            meta = manifest["meta"]
        except Exception:
            return "the step's own record is unreadable"
        strip = lambda d: {k: v for k, v in d.items() if k not in (_MANIFEST_KEY, _SELF_KEY)}
        a, b = strip(pointer), strip(meta)
        diff = sorted(k for k in set(a) | set(b) if a.get(k, "<absent>") != b.get(k, "<absent>"))
        if not diff:
            return "no field differs from the step's own record"
        shown = ", ".join(f"{k!r} is {a.get(k, '<absent>')!r}, the step recorded "
                          f"{b.get(k, '<absent>')!r}" for k in diff[:3])
        return shown[:300]

    @staticmethod
    def _public(pointer: dict) -> dict:
        return {k: v for k, v in pointer.items() if k not in (_MANIFEST_KEY, _SELF_KEY)}

    def latest(self) -> dict | None:
        """The metadata of the latest committed checkpoint (with ``step`` and ``path``), or None.

        Checks ``latest.json`` itself (readable JSON object, a ``path`` to an existing step, its
        own sha256) but not the step's files; :meth:`restore` checks those. Raises
        :class:`CheckpointError` when the pointer is damaged.
        """
        pointer = self._read_pointer()
        return None if pointer is None else self._public(pointer)

    # ---- save --------------------------------------------------------------------------

    def save(self, step: int, tree, meta: dict | None = None, writer: bool = True) -> None:
        """Save ``tree`` as checkpoint ``step`` and make it the latest, atomically.

        With several processes every process calls this with the same ``step`` and tree:
        orbax's save is collective (barriers; for numpy leaves only process 0 writes bytes).
        The ``writer`` (process 0) also does this class's file work around it (removing a
        leftover of the step before orbax's first barrier, checksums, ``latest.json``,
        pruning), which must run once; the others make only the orbax call, with the same
        checkpointer and host conversion so that their barrier sequence matches.
        """
        target = self.directory / f"step_{step:06d}"
        if writer and target.exists():  # a leftover of an interrupted save of this same step
            shutil.rmtree(target)
        ck = _checkpointer()
        ck.save(target.resolve(), _to_host(tree))
        ck.wait_until_finished()
        if not writer:
            return
        self._commit(target, {**(meta or {}), "step": step, "path": target.name})
        self._prune(step, target)

    def _commit(self, target: Path, record: dict) -> None:
        """Checksum the orbax-committed ``target``, then point ``latest.json`` at it."""
        record = {k: v for k, v in _json_normal(record).items() if k not in (_MANIFEST_KEY, _SELF_KEY)}
        manifest_sha = write_checksums(target, meta=record)
        pointer = {**record, _MANIFEST_KEY: manifest_sha}
        pointer[_SELF_KEY] = _sha256_bytes(_canonical(pointer))
        atomic_write_json(self._pointer, pointer)

    def _prune(self, step: int, target: Path) -> None:
        """Delete all steps but ``target`` and the newest ``keep - 1`` committed older ones."""
        older = [p for n, p in self._steps() if n < step and (p / CHECKSUMS).is_file()]
        survivors = {target} | set(older[-(self.keep - 1):] if self.keep > 1 else [])
        for _, p in self._steps():
            if p not in survivors:  # older ones, uncommitted ones, and orphans beyond ``step``
                shutil.rmtree(p, ignore_errors=True)

    # ---- restore -----------------------------------------------------------------------

    def _restore_step(self, step_dir: Path, like, expected_sha: str | None, pointer: dict | None):
        """Verify then restore one step; ``(tree, meta)``. Raises CheckpointError."""
        if pointer is not None and expected_sha is None and not (step_dir / CHECKSUMS).exists():
            warnings.warn(CheckpointWarning(
                f"{step_dir}: written without checksums (an older aero_jax); restored unverified"),
                stacklevel=3)
            return _orbax_restore(step_dir, like), self._public(pointer)
        meta = verify_checksums(step_dir, expected_sha)
        if meta is None:
            raise CheckpointError(f"{step_dir / CHECKSUMS}: has no 'meta' record of the step")
        if pointer is not None and _canonical(self._public(pointer)) != _canonical(meta):
            raise CheckpointError(f"{self._pointer}: differs from the step's own record "
                                  f"({self._edited_fields(pointer)})")
        return _orbax_restore(step_dir, like), dict(meta)

    def _older_candidates(self, below: int | None) -> list[Path]:
        """Committed step directories (with a manifest), newest first, numbered below ``below``."""
        return [p for n, p in reversed(self._steps())
                if (below is None or n < below) and (p / CHECKSUMS).is_file()]

    def restore(self, like, fallback: bool = False):
        """Restore the latest checkpoint into the structure of ``like``; ``(tree, meta)``.

        Everything is verified before orbax reads a byte. A damaged latest checkpoint raises
        :class:`CheckpointError`; with ``fallback=True`` the newest intact older step is
        restored instead, with a :class:`CheckpointWarning` and ``meta["fallback_from"]``
        giving the reason. Raises ``FileNotFoundError`` when there is no ``latest.json``.
        """
        if not self._pointer.exists():
            raise FileNotFoundError(f"{self.directory}: no checkpoint to resume from")
        pointer, below = None, None
        try:
            pointer = self._read_pointer()
            below = pointer["step"]
            return self._restore_step(self.directory / pointer["path"], like,
                                      pointer.get(_MANIFEST_KEY), pointer)
        except CheckpointError as err:
            first = err
        if not fallback:
            intact = self._find_intact(below)
            if intact is None:
                raise CheckpointError(f"{first}; no older intact checkpoint to fall back to") from first
            raise CheckpointError(f"{first}; an intact checkpoint {intact.name} exists: "
                                  f"restore with fallback=True to resume from it",
                                  fallback=intact.name) from first
        for cand in self._older_candidates(below):
            try:
                tree, meta = self._restore_step(cand, like, None, None)
            except CheckpointError:
                continue
            warnings.warn(CheckpointWarning(f"{first}; resuming from the newest intact checkpoint "
                                            f"{cand.name} instead"), stacklevel=2)
            return tree, {**meta, "fallback_from": str(first)}
        raise CheckpointError(f"{first}; no older intact checkpoint to fall back to") from first

    def _find_intact(self, below: int | None) -> Path | None:
        """The newest older step whose files all pass their checksums, or None."""
        for cand in self._older_candidates(below):
            try:
                if verify_checksums(cand) is not None:
                    return cand
            except CheckpointError:
                continue
        return None


# --------------------------------------------------------------------------------------
# Trained policies
# --------------------------------------------------------------------------------------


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
    tmp_dir = out_dir / (POLICIES_DIR + ".tmp")
    if writer:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    ck = _checkpointer()
    ck.save(tmp_dir.resolve(), _to_host(params))
    ck.wait_until_finished()
    if not writer:
        return
    manifest_sha = write_checksums(tmp_dir)
    shutil.rmtree(ck_dir, ignore_errors=True)
    os.replace(tmp_dir, ck_dir)
    _fsync_dir(out_dir)
    index = _json_normal({
        "arms": list(arms), "seeds": int(n_seeds), "hidden": list(hidden),
        "specs": {a: arm_specs[a] for a in arms}, _MANIFEST_KEY: manifest_sha,
    })
    index[_INDEX_SELF_KEY] = _sha256_bytes(_canonical(index))
    atomic_write_json(out_dir / POLICIES_INDEX, index)


def _read_index(path: Path) -> dict:
    """``policies.json`` parsed and checked (with its integrity keys); CheckpointError if bad."""
    index_file = path / POLICIES_INDEX
    if not index_file.is_file():
        raise FileNotFoundError(f"{path}: no {POLICIES_INDEX}; is this a sweep output directory?")
    index, _ = _read_json_file(index_file, "the policy index")
    if not isinstance(index, dict):
        raise CheckpointError(f"{index_file}: holds a JSON {type(index).__name__}, not an object; "
                              f"the index is corrupted")
    if _INDEX_SELF_KEY in index:
        rest = {k: v for k, v in index.items() if k != _INDEX_SELF_KEY}
        if _sha256_bytes(_canonical(rest)) != index[_INDEX_SELF_KEY]:
            raise CheckpointError(f"{index_file}: content differs from its recorded sha256; it was "
                                  f"edited or corrupted")
    elif _MANIFEST_KEY in index or (path / POLICIES_DIR / CHECKSUMS).exists():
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
    return {k: v for k, v in index.items() if k not in (_MANIFEST_KEY, _INDEX_SELF_KEY)}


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
    from aero_jax.task import env as env_lib  # local: env imports this package's config

    path = Path(path)
    index_file = path / POLICIES_INDEX
    index = _read_index(path)
    if arm not in index["arms"]:
        raise ValueError(f"{index_file}: unknown arm {arm!r}; valid arms: {', '.join(index['arms'])}")
    if not 0 <= seed < index["seeds"]:
        raise ValueError(f"{index_file}: seed {seed} out of range; valid seeds: 0..{index['seeds'] - 1}")
    ck_dir = path / POLICIES_DIR
    if _MANIFEST_KEY in index:
        verify_checksums(ck_dir, index[_MANIFEST_KEY])
    elif not ck_dir.is_dir():
        raise CheckpointError(f"{ck_dir}: missing; {index_file.name} has no policies to load")
    else:
        warnings.warn(CheckpointWarning(f"{ck_dir}: written without checksums (an older aero_jax); "
                                        f"loaded unverified"), stacklevel=2)
    stacked = _orbax_restore(ck_dir)
    a = index["arms"].index(arm)
    params = jax.tree.map(lambda x: np.asarray(x[a, seed]), stacked)
    spec = index["specs"][arm]
    env_params = env_lib.make_params(spec["preset"], where=str(index_file), **spec.get("overrides", {}))
    return LoadedPolicy(params=params, env_params=env_params, arm=arm, seed=seed,
                        hidden=tuple(index["hidden"]))
