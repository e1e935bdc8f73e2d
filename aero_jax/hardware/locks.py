"""One process per output directory and per device: advisory locks the kernel drops on exit.

Two ``train --out D`` started 2 s apart both exited 0 with 768 training rows for 384 steps and
one run's checkpoints over the other's; an ``eval --out`` into a running training interleaved
its rows into the training log (issue 38). :func:`hold` takes, for the life of a command,

* ``OUT/.lock``: the output directory (as the sweep locks its own, ``aero_jax.sweep.lock``;
  the device side does not import the sweep, so this is its own small copy of the idea);
* for the real Aero 2, a lock per board in the temporary directory
  (``aero_jax-quanser-BOARD.lock``): two processes driving one board would fight over its
  outputs and its watchdog. The twin is a per-process object and needs none.

``fcntl.flock(LOCK_EX | LOCK_NB)``: a lock held by a live process is refused at once with the
holder's pid (:class:`LockedError`, a ``ValueError``: the command exits 2 with one line); one
left by a process that died, however it died, is free again. Local to one machine (not NFS).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import tempfile
import time
from pathlib import Path

LOCK_NAME = ".lock"


class LockedError(ValueError):
    """The directory or the device is in use by a live process."""


class _Lock:
    def __init__(self, path: Path, what: str):
        self.path, self.what, self._fd = Path(path), what, None

    def acquire(self) -> "_Lock":
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 512, 0).decode("utf-8", "replace").strip() or "another process"
            os.close(fd)
            raise LockedError(
                f"{self.what} is in use by {holder} ({self.path}); wait for that command to end or "
                f"stop it, or choose another"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%H:%M:%S')}".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            if os.path.samestat(os.fstat(fd), os.stat(self.path)):
                os.unlink(self.path)
        except OSError:
            pass
        finally:
            os.close(fd)


def _device_lock_path(backend_info: dict) -> Path | None:
    """The lock file of the device a command drives (None: the twin)."""
    if backend_info.get("name") != "quanser":
        return None
    board = "".join(c if c.isalnum() else "_" for c in str(backend_info.get("board_id", "0")))
    return Path(tempfile.gettempdir()) / f"aero_jax-quanser-{board}.lock"


@contextlib.contextmanager
def hold(out, backend_info: dict):
    """Lock the device of ``backend_info`` (the real Aero 2's board) and the directory ``out``
    (created if missing) for the ``with`` body; :class:`LockedError` if either is in use."""
    locks = []
    try:
        device = _device_lock_path(backend_info)
        if device is not None:
            locks.append(_Lock(device, f"the Aero 2 board {backend_info.get('board_id')!r}").acquire())
        if out is not None:
            Path(out).mkdir(parents=True, exist_ok=True)
            locks.append(_Lock(Path(out) / LOCK_NAME, f"--out {out}").acquire())
        yield
    finally:
        for lock in reversed(locks):
            lock.release()
