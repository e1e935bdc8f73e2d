"""Numbered, atomically committed, checksum-verified orbax checkpoints.

:class:`Checkpointer` keeps numbered orbax checkpoints ``step_NNNNNN/`` and a ``latest.json``
pointer. After orbax has committed a step, a checksum manifest ``checksums.json`` (the size and
sha256 of every file of the step, and the step's metadata) is written into the step, then
``latest.json`` (the metadata, the manifest's sha256 and its own sha256) replaces the old
pointer. Older steps are deleted only after that, keeping the newest ``keep`` (default 2: the
previous step survives as a fallback). :meth:`Checkpointer.restore` verifies the pointer, the
manifest and every file before orbax reads anything; any mismatch raises
:class:`CheckpointError` naming the file and the problem. :func:`write_checksums` and
:func:`verify_checksums` do the same for any directory (the trained policies use them).

Fallback: ``restore(like)`` refuses a damaged newest step; if an older step is intact, the
error says so (and carries its name in :attr:`CheckpointError.fallback`).
``restore(like, fallback=True)`` resumes from the newest intact step instead, issues a
:class:`CheckpointWarning` and marks the returned metadata with ``"fallback_from"`` (the
one-line reason the newer step was refused). The metadata returned is always the restored
step's own (from its manifest), so its fields match the tree.

Layouts: a tree that gained fields since older checkpoints were written restores those with
``restore(lambda meta: ..., ...)``, a function of the step's metadata that gives the structure to
restore into: for an older layout :func:`without_paths` of today's structure, whose restored
tree :func:`fill_paths` completes with today's defaults (the sweep records its layout as the
``tree_layout`` of its metadata: :mod:`aero_jax.sweep.runner`).
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import logging
import re
import shutil
import sys
import warnings
from pathlib import Path

import jax
import numpy as np

from aero_jax.store.files import atomic_write_bytes, atomic_write_json, read_json_bytes

CHECKSUMS = "checksums.json"
"""The checksum manifest inside a step directory (and inside a sweep's ``policies/``)."""
POINTER = "latest.json"
CHECKSUMS_FORMAT = "aero_jax-checksums-1"
MANIFEST_KEY = "checksums_sha256"  # in latest.json / policies.json: sha256 of the manifest
_SELF_KEY = "pointer_sha256"  # in latest.json: sha256 of its other fields
_STEP_RE = re.compile(r"^step_(\d+)$")
UPGRADE_COMMAND = "python -m aero_jax.analysis.upgrade"
FALLBACK_HINT = "resume with --resume --fallback (restore(..., fallback=True))"
"""How the commands let a user resume from an older intact step, named in the refusals."""
"""Rewrites files of older aero_jax versions (no checksums) in today's format."""


def old_format(path, what: str) -> str:
    """The one-line refusal of a file in an older aero_jax format, naming the upgrade command."""
    return (
        f"{path}: {what} written by an older aero_jax (no checksums); rewrite it in today's format "
        f"with {UPGRADE_COMMAND} DIR"
    )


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
# Checksums
# --------------------------------------------------------------------------------------


def canonical(obj) -> bytes:
    """The bytes hashed for a JSON object: key-sorted, compact, ASCII."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def json_normal(obj):
    """``obj`` as it reads back from JSON (numpy scalars etc. via ``str``), so hashes agree."""
    return json.loads(json.dumps(obj, default=str))


def sha256_bytes(data: bytes) -> str:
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
    files = {
        rel: {"size": (directory / rel).stat().st_size, "sha256": _sha256_file(directory / rel)}
        for rel in _data_files(directory)
    }
    manifest = {"format": CHECKSUMS_FORMAT, "files": files}
    if meta is not None:
        manifest["meta"] = meta
    data = (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()
    atomic_write_bytes(directory / CHECKSUMS, data)
    return sha256_bytes(data)


def read_json_file(path: Path, what: str):
    """``(parsed JSON, bytes)`` of a file; an unreadable, empty, non-UTF-8 or non-JSON file is a
    :class:`CheckpointError` naming it."""
    return read_json_bytes(path, what, error=CheckpointError)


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
    manifest, data = read_json_file(mpath, "the checksum manifest")
    if expected_sha256 is not None and sha256_bytes(data) != expected_sha256:
        raise CheckpointError(
            f"{mpath}: its sha256 differs from the one recorded for it; the manifest was corrupted or replaced"
        )
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict) or manifest.get("format") != CHECKSUMS_FORMAT:
        raise CheckpointError(f"{mpath}: not an {CHECKSUMS_FORMAT} manifest (no 'files' object)")
    present = set(_data_files(directory))
    missing, extra = sorted(set(files) - present), sorted(present - set(files))
    if missing:
        raise CheckpointError(
            f"{directory / missing[0]}: missing (listed in {mpath.name}); the checkpoint is incomplete"
        )
    if extra:
        raise CheckpointError(
            f"{directory / extra[0]}: unexpected file, not in {mpath.name}; the checkpoint was altered"
        )
    for rel in sorted(files):
        entry, path = files[rel], directory / rel
        if not isinstance(entry, dict) or "size" not in entry or "sha256" not in entry:
            raise CheckpointError(f"{mpath}: malformed entry for {rel!r}")
        size = path.stat().st_size
        if size != entry["size"]:
            raise CheckpointError(
                f"{path}: {size} bytes, {entry['size']} expected; the file was truncated or overwritten"
            )
        if _sha256_file(path) != entry["sha256"]:
            raise CheckpointError(f"{path}: sha256 differs from {mpath.name}; the file is corrupted")
    meta = manifest.get("meta")
    return meta if isinstance(meta, dict) else None


def without_paths(tree, paths) -> dict:
    """``tree`` as orbax stores it (nested dicts of its field and key names:
    ``orbax.checkpoint.tree.serialize_tree``, host arrays) without the dotted ``paths``
    (``"state.episodes"``): the structure a checkpoint written before those fields existed restores into."""
    import orbax.checkpoint as ocp  # imported lazily: it is slow to import

    serial = ocp.tree.serialize_tree(to_host(tree), keep_empty_nodes=True)
    for path in paths:
        *parents, name = path.split(".")
        node = serial
        for part in parents:
            node = node[part]
        del node[name]
    return serial


def fill_paths(restored: dict, defaults):
    """``defaults``' tree (its types and structure) with the leaves of ``restored`` (a tree restored
    into :func:`without_paths`) wherever it has them, ``defaults``' own leaves where it lacks them."""
    import orbax.checkpoint as ocp  # imported lazily: it is slow to import

    def merge(base, new):
        if isinstance(base, dict) and isinstance(new, dict):
            return {k: merge(v, new[k]) if k in new else v for k, v in base.items()}
        return new

    merged = merge(ocp.tree.serialize_tree(to_host(defaults), keep_empty_nodes=True), restored)
    return ocp.tree.deserialize_tree(merged, defaults, keep_empty_nodes=True)


def orbax_restore(directory: Path, like=None):
    """orbax restore; any failure of orbax becomes a CheckpointError naming the step and cause."""
    args = (directory.resolve(),) if like is None else (directory.resolve(), to_host(like))
    try:
        return orbax_checkpointer().restore(*args)
    except Exception as err:  # orbax/tensorstore raise many types; all mean "unreadable"
        cause = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise CheckpointError(f"{directory}: orbax could not restore it ({type(err).__name__}: {cause[:300]})") from err


_DISK_FULL = ("RESOURCE_EXHAUSTED", "No space left on device", "ENOSPC", "Disk quota exceeded")


def orbax_save(directory: Path, tree) -> None:
    """orbax's save of ``tree`` to ``directory``, waited for. Whatever orbax or tensorstore raises
    becomes an ``OSError`` (``ENOSPC`` for a full disk): a failed save is a fault of the file
    system, reported in one line by the commands, never a traceback of orbax's threads. Ctrl-C
    while orbax's threads write stops their work before it propagates."""
    ck = orbax_checkpointer()
    quiet = _OrbaxNoise()
    try:
        with quiet:
            ck.save(Path(directory).resolve(), to_host(tree))
            ck.wait_until_finished()
    except KeyboardInterrupt:
        quiet.keep_quiet(ck)
        raise
    except OSError:
        quiet.keep_quiet(ck)
        raise
    except Exception as err:  # ValueError(RESOURCE_EXHAUSTED...), RuntimeError(Event loop is closed), ...
        quiet.keep_quiet(ck)
        text = str(err)
        if isinstance(err, RuntimeError) and not any(s in text for s in (*_DISK_FULL, "Event loop is closed")):
            raise  # a lost peer process (JAX's collectives): the commands report that as such
        cause = (text.strip().splitlines() or [type(err).__name__])[0][:300]
        code = errno.ENOSPC if any(s in text for s in _DISK_FULL) else errno.EIO
        raise OSError(code, f"orbax could not save it ({type(err).__name__}: {cause})", str(directory)) from err


class _OrbaxNoise:
    """While orbax saves: its threads' failures logged through absl (a traceback each) and what
    tensorstore's callbacks print once asyncio's loop is closed (``Event loop is closed``, through
    ``sys.excepthook``) are held back, since the failure reaches the caller as one exception (a
    full disk once printed 273 lines of them around the command's one line). A successful save
    lets the held records through again (there are none in practice); a failed one drops them
    once orbax is closed (:meth:`keep_quiet`)."""

    def __init__(self):
        self.held: list = []
        self._old_stderr = None

    def filter(self, record) -> bool:  # logging.Filter's protocol, for the absl logger
        if record.levelno >= logging.ERROR:
            self.held.append(record)
            return False
        return True

    def _excepthook(self, kind, value, tb) -> None:
        if not (isinstance(value, RuntimeError) and "Event loop is closed" in str(value)):
            self._old_hook(kind, value, tb)

    def __enter__(self):
        logging.getLogger("absl").addFilter(self)
        self._old_hook, sys.excepthook = sys.excepthook, self._excepthook
        # tensorstore prints its callbacks' failures to sys.stderr itself (PyErr_Display): held too.
        self._old_stderr, sys.stderr = sys.stderr, io.StringIO()
        return self

    def __exit__(self, kind, value, tb) -> None:
        if kind is None:
            self.release()
        elif not isinstance(value, (Exception, KeyboardInterrupt)):
            self._restore_stderr()  # SystemExit and the like: orbax_save's handlers do not see them

    def _restore_stderr(self) -> str:
        """Put the real stderr back (once); what was held."""
        if self._old_stderr is None:
            return ""
        held, sys.stderr, self._old_stderr = sys.stderr, self._old_stderr, None
        return held.getvalue() if isinstance(held, io.StringIO) else ""

    def release(self) -> None:
        logging.getLogger("absl").removeFilter(self)
        if sys.excepthook == self._excepthook:
            sys.excepthook = self._old_hook
        text = self._restore_stderr()  # first: sys.stderr.write(...) would look up the held buffer's write
        sys.stderr.write(text)
        for record in self.held:
            logging.getLogger(record.name).handle(record)
        self.held = []

    def keep_quiet(self, ck) -> None:
        """After a failed save: close orbax (its dying threads log and print into what is held),
        drop what was held, and take the filters off again (a long-lived caller, the tuner, keeps
        seeing later errors)."""
        _quiet_close(ck)
        self._restore_stderr()
        self.held = []
        logging.getLogger("absl").removeFilter(self)
        if sys.excepthook == self._excepthook:
            sys.excepthook = self._old_hook


def _quiet_close(ck) -> None:
    """Close an interrupted orbax checkpointer, swallowing what its dying threads raise."""
    try:
        ck.close()
    except BaseException:  # noqa: BLE001 - shutting down after Ctrl-C: nothing of this matters
        pass


def orbax_checkpointer():
    import orbax.checkpoint as ocp  # imported lazily: it is slow to import

    return ocp.StandardCheckpointer()


def to_host(tree):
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
        pointer, _ = read_json_file(path, "the checkpoint pointer")
        if not isinstance(pointer, dict):
            raise CheckpointError(
                f"{path}: holds a JSON {type(pointer).__name__}, not an object; the pointer is corrupted"
            )
        name = pointer.get("path")
        step_name = _STEP_RE.match(name) if isinstance(name, str) else None
        if step_name is None or not isinstance(name, str):
            what = "has no 'path'" if "path" not in pointer else f"has 'path' {name!r}, not step_NNNNNN"
            raise CheckpointError(f"{path}: {what}; the pointer is corrupted")
        if not isinstance(pointer.get("step"), int) or int(step_name.group(1)) != pointer["step"]:
            raise CheckpointError(f"{path}: 'step' {pointer.get('step')!r} does not match 'path' {name!r}")
        if _SELF_KEY in pointer:
            recorded = pointer[_SELF_KEY]
            rest = {k: v for k, v in pointer.items() if k != _SELF_KEY}
            if sha256_bytes(canonical(rest)) != recorded:
                raise CheckpointError(
                    f"{path}: content differs from its recorded sha256 "
                    f"({self._edited_fields(rest)}); it was edited or corrupted"
                )
            if MANIFEST_KEY not in pointer:
                raise CheckpointError(f"{path}: lacks '{MANIFEST_KEY}'; the pointer was edited")
        elif MANIFEST_KEY in pointer or (self.directory / name / CHECKSUMS).exists():
            raise CheckpointError(
                f"{path}: lacks its '{_SELF_KEY}' although the checkpoint has checksums; the pointer was edited"
            )
        else:
            raise CheckpointError(old_format(path, "a checkpoint"))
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
        strip = lambda d: {k: v for k, v in d.items() if k not in (MANIFEST_KEY, _SELF_KEY)}
        a, b = strip(pointer), strip(meta)
        diff = sorted(k for k in set(a) | set(b) if a.get(k, "<absent>") != b.get(k, "<absent>"))
        if not diff:
            return "no field differs from the step's own record"
        shown = ", ".join(
            f"{k!r} is {a.get(k, '<absent>')!r}, the step recorded {b.get(k, '<absent>')!r}" for k in diff[:3]
        )
        return shown[:300]

    @staticmethod
    def _public(pointer: dict) -> dict:
        return {k: v for k, v in pointer.items() if k not in (MANIFEST_KEY, _SELF_KEY)}

    def latest(self, fallback: bool = False) -> dict | None:
        """The metadata of the latest committed checkpoint (with ``step`` and ``path``), or None
        when there is none.

        Checks ``latest.json`` itself (readable JSON object, a ``path`` to an existing step, its
        own sha256) but not the step's files; :meth:`restore` checks those. Raises
        :class:`CheckpointError` when the pointer is damaged, or missing beside committed steps
        (it was deleted: starting afresh would lose them). With ``fallback`` those cases give the
        metadata of the newest intact step instead (what :meth:`restore` with ``fallback`` restores).
        """
        try:
            pointer = self._read_pointer()
        except CheckpointError:
            if not fallback:
                raise
            pointer = None
        if pointer is not None:
            return self._public(pointer)
        committed = self._older_candidates(None)
        if not committed:
            return None
        if not fallback:
            raise CheckpointError(
                f"{self._pointer}: missing beside the committed {committed[0].name}; the pointer "
                f"was deleted: {FALLBACK_HINT} from the newest intact step"
            )
        intact = self._find_intact(None)
        if intact is None:
            raise CheckpointError(f"{self.directory}: no intact checkpoint to fall back to")
        return verify_checksums(intact)

    def upgrade(self) -> bool:
        """Give a checkpoint of an older aero_jax (a ``latest.json`` without hashes, a step without
        ``checksums.json``) its checksum manifest and a self-hashed pointer, leaving orbax's files
        as they are; True if it did. The step must still be readable by orbax."""
        if not self._pointer.exists():
            return False
        pointer, _ = read_json_file(self._pointer, "the checkpoint pointer")
        if not isinstance(pointer, dict) or _SELF_KEY in pointer or MANIFEST_KEY in pointer:
            return False
        name = pointer.get("path")
        if not isinstance(name, str) or not _STEP_RE.match(name) or not (self.directory / name).is_dir():
            raise CheckpointError(f"{self._pointer}: points at {name!r}, not a step directory of {self.directory}")
        orbax_restore(self.directory / name)  # refuse to bless what orbax cannot read
        self._commit(self.directory / name, pointer)
        return True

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
        orbax_save(target, tree)
        if not writer:
            return
        self._commit(target, {**(meta or {}), "step": step, "path": target.name})
        self._prune(step, target)

    def _commit(self, target: Path, record: dict) -> None:
        """Checksum the orbax-committed ``target``, then point ``latest.json`` at it."""
        record = {k: v for k, v in json_normal(record).items() if k not in (MANIFEST_KEY, _SELF_KEY)}
        manifest_sha = write_checksums(target, meta=record)
        pointer = {**record, MANIFEST_KEY: manifest_sha}
        pointer[_SELF_KEY] = sha256_bytes(canonical(pointer))
        atomic_write_json(self._pointer, pointer)

    def _prune(self, step: int, target: Path) -> None:
        """Delete all steps but ``target`` and the newest ``keep - 1`` committed older ones."""
        older = [p for n, p in self._steps() if n < step and (p / CHECKSUMS).is_file()]
        survivors = {target} | set(older[-(self.keep - 1) :] if self.keep > 1 else [])
        for _, p in self._steps():
            if p not in survivors:  # older ones, uncommitted ones, and orphans beyond ``step``
                shutil.rmtree(p, ignore_errors=True)

    def prune_to_latest(self) -> None:
        """Delete every step but the one ``latest.json`` points at (a finished run's last state)."""
        pointer = self._read_pointer()
        if pointer is None:
            return
        for _, p in self._steps():
            if p.name != pointer["path"]:
                shutil.rmtree(p, ignore_errors=True)

    # ---- restore -----------------------------------------------------------------------

    def _restore_step(self, step_dir: Path, like, expected_sha: str | None, pointer: dict | None):
        """Verify then restore one step; ``(tree, meta)``. Raises CheckpointError. ``like`` may be
        a function of the step's metadata (its layout) that gives the structure."""
        meta = verify_checksums(step_dir, expected_sha)
        if meta is None:
            raise CheckpointError(f"{step_dir / CHECKSUMS}: has no 'meta' record of the step")
        if pointer is not None and canonical(self._public(pointer)) != canonical(meta):
            raise CheckpointError(
                f"{self._pointer}: differs from the step's own record ({self._edited_fields(pointer)})"
            )
        return orbax_restore(step_dir, like(dict(meta)) if callable(like) else like), dict(meta)

    def _older_candidates(self, below: int | None) -> list[Path]:
        """Committed step directories (with a manifest), newest first, numbered below ``below``."""
        return [p for n, p in reversed(self._steps()) if (below is None or n < below) and (p / CHECKSUMS).is_file()]

    def restore(self, like, fallback: bool = False):
        """Restore the latest checkpoint into the structure of ``like`` (or of ``like(meta)``, a
        function of the step's own metadata: the layout it was written in); ``(tree, meta)``.

        Everything is verified before orbax reads a byte. A damaged latest checkpoint raises
        :class:`CheckpointError`; with ``fallback=True`` the newest intact older step is
        restored instead, with a :class:`CheckpointWarning` and ``meta["fallback_from"]``
        giving the reason. Raises ``FileNotFoundError`` when there is no ``latest.json``.
        """
        if not self._pointer.exists() and not self._older_candidates(None):
            raise FileNotFoundError(f"{self.directory}: no checkpoint to resume from")
        pointer, below = None, None
        try:
            if not self._pointer.exists():
                raise CheckpointError(f"{self._pointer}: missing beside committed steps; the pointer was deleted")
            pointer = self._read_pointer()
            if pointer is None:  # exists() above, gone now: a concurrent delete
                raise CheckpointError(f"{self._pointer}: vanished while being read")
            below = pointer["step"]
            return self._restore_step(self.directory / pointer["path"], like, pointer.get(MANIFEST_KEY), pointer)
        except CheckpointError as err:
            first = err
        if not fallback:
            intact = self._find_intact(below)
            if intact is None:
                raise CheckpointError(f"{first}; no older intact checkpoint to fall back to") from first
            raise CheckpointError(
                f"{first}; an intact checkpoint {intact.name} exists: {FALLBACK_HINT} from it", fallback=intact.name
            ) from first
        for cand in self._older_candidates(below):
            try:
                tree, meta = self._restore_step(cand, like, None, None)
            except CheckpointError:
                continue
            warnings.warn(
                CheckpointWarning(f"{first}; resuming from the newest intact checkpoint {cand.name} instead"),
                stacklevel=2,
            )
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
