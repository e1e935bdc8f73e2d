"""An advisory lock on an output directory, so two runs never write into the same one.

``with OutputLock(out) as lock:`` takes ``fcntl.flock(LOCK_EX | LOCK_NB)`` on ``out/.lock`` and
writes the holder (pid, host, start time, command) into it. The kernel drops a flock when its
process dies, however it dies, so:

* a lock held by a live process raises :class:`LockedError` naming that holder;
* a ``.lock`` file left by a process that was killed (its flock is gone) is taken over, and the
  dead holder's record is kept in :attr:`OutputLock.took_over_from` for the caller to report.

On exit the file is removed, then the lock released. ``flock`` is local to one machine: it
does not protect a directory shared over NFS between hosts (the host in the message helps to
see that case). The descriptor is close-on-exec; a forked child that outlives the parent keeps
the lock until it exits.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

LOCK_NAME = ".lock"
_ATTEMPTS = 20  # re-opens when a releasing holder unlinks the file between our open and flock


class LockedError(ValueError):
    """The output directory is locked by a live process; ``holder`` is its record (or {})."""

    def __init__(self, message: str, holder: dict):
        super().__init__(message)
        self.holder = holder


def describe(holder: dict | None) -> str:
    """``pid 123 on host since 2024-01-01T12:00:00+0000`` from a holder record."""
    if not holder:
        return "an unknown process (no holder recorded)"
    if "raw" in holder:
        return f"an unknown process (unreadable record {holder['raw'][:60]!r})"
    return f"pid {holder.get('pid', '?')} on {holder.get('host', '?')} since {holder.get('since', '?')}"


def _parse(data: bytes) -> dict | None:
    """A holder record from the lock file's bytes: None if empty, ``{"raw": ...}`` if garbled."""
    if not data.strip():
        return None
    try:
        rec = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return {"raw": data.decode("utf-8", "replace")}
    return rec if isinstance(rec, dict) else {"raw": data.decode("utf-8", "replace")}


def _read_fd(fd: int) -> bytes:
    """All bytes of the open file ``fd`` (read from offset 0, leaves the offset alone)."""
    chunks, offset = [], 0
    while True:
        chunk = os.pread(fd, 65536, offset)
        if not chunk:
            return b"".join(chunks)
        chunks.append(chunk)
        offset += len(chunk)


def read_holder(directory) -> dict | None:
    """The record in ``directory/.lock`` (whether or not anyone still holds it), or None."""
    try:
        return _parse((Path(directory) / LOCK_NAME).read_bytes())
    except FileNotFoundError:
        return None


class OutputLock:
    """Exclusive advisory lock on ``directory`` for the life of a run (a context manager).

    ``holder`` is this process's record once acquired; ``took_over_from`` is the record of a
    dead process whose stale lock file was taken over, else None.
    """

    def __init__(self, directory):
        self.directory = Path(directory)
        self.path = self.directory / LOCK_NAME
        self.holder: dict | None = None
        self.took_over_from: dict | None = None
        self._fd: int | None = None

    def _open_locked(self) -> int:
        """Open and flock the current ``.lock`` file; its fd. Raises LockedError if held."""
        for _ in range(_ATTEMPTS):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _parse(_read_fd(fd)) or {}
                os.close(fd)
                raise LockedError(
                    f"{self.path}: the output directory is in use by "
                    f"{describe(holder)}; wait for that run to finish, stop it, or "
                    f"choose another output directory",
                    holder,
                ) from None
            # A holder that was releasing may have unlinked the file we opened: then our
            # flock is on a dead inode and a third process could lock a new file. Retry.
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                return fd
            os.close(fd)
        raise LockedError(
            f"{self.path}: the lock file keeps being replaced; another process is "
            f"starting and stopping runs here, retry later",
            {},
        )

    def acquire(self) -> "OutputLock":
        """Take the lock (creating ``directory``), record this process in it; ``self``."""
        if self._fd is not None:
            raise RuntimeError(f"{self.path}: OutputLock acquired twice by the same object")
        self.directory.mkdir(parents=True, exist_ok=True)
        fd = self._open_locked()
        try:
            self.took_over_from = _parse(_read_fd(fd))  # a record left by a dead process
            self.holder = {
                "pid": os.getpid(),
                "host": socket.gethostname(),
                "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "command": " ".join(sys.argv)[:500],
            }
            data = (json.dumps(self.holder, sort_keys=True) + "\n").encode()
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0)
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        return self

    def release(self) -> None:
        """Remove the lock file, then drop the lock (in this order: see ``_open_locked``)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            if os.path.samestat(os.fstat(fd), os.stat(self.path)):
                os.unlink(self.path)
        except FileNotFoundError:
            pass  # removed by hand; nothing to clean
        finally:
            os.close(fd)  # closing the last descriptor releases the flock

    @property
    def locked(self) -> bool:
        """Whether this object holds the lock."""
        return self._fd is not None

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
