"""OutputLock: a second process is refused, a killed holder's stale lock is taken over."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from aero_jax.sweep.lock import LOCK_NAME, LockedError, OutputLock, read_holder

REPO = Path(__file__).resolve().parent.parent
HOLDER = (
    "import sys\n"
    "from aero_jax.sweep.lock import OutputLock\n"
    "lock = OutputLock(sys.argv[1]).acquire()\n"
    "print('locked', flush=True)\n"
    "sys.stdin.read()\n"  # hold until the test closes stdin (or kills us)
    "lock.release()\n"
)


@pytest.fixture
def holder(tmp_path):
    """A second process holding the lock on ``tmp_path/out``; yields the Popen."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(tmp_path / "out")],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:
        assert proc.stdout.readline().strip() == "locked"
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)


def test_lock_records_the_holder_and_is_removed_on_exit(tmp_path):
    out = tmp_path / "out"
    with OutputLock(out) as lock:
        rec = json.loads((out / LOCK_NAME).read_text())
        assert rec["pid"] == os.getpid() and rec["host"] == socket.gethostname() and rec["since"]
        assert lock.holder == rec and lock.took_over_from is None and lock.locked
    assert not (out / LOCK_NAME).exists() and not lock.locked
    with OutputLock(out) as again:  # reusable after release
        assert again.took_over_from is None


def test_a_live_holder_in_another_process_is_refused(holder, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(LockedError, match=f"in use by pid {holder.pid} on {socket.gethostname()} since") as err:
        OutputLock(out).acquire()
    assert err.value.holder["pid"] == holder.pid and "\n" not in str(err.value)
    assert read_holder(out)["pid"] == holder.pid  # the refused attempt left the record alone
    holder.stdin.close()  # the holder releases normally: the file goes, the lock is free
    holder.wait(timeout=30)
    assert not (out / LOCK_NAME).exists()
    with OutputLock(out) as lock:
        assert lock.took_over_from is None


def test_a_killed_holder_leaves_a_stale_lock_that_is_taken_over(holder, tmp_path):
    out = tmp_path / "out"
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=30)
    assert read_holder(out)["pid"] == holder.pid  # the file survives a SIGKILL
    with OutputLock(out) as lock:
        assert lock.took_over_from["pid"] == holder.pid
        assert read_holder(out)["pid"] == os.getpid()
    assert not (out / LOCK_NAME).exists()


def test_stale_lock_file_of_a_dead_process(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    dead = {"pid": 999999, "host": "elsewhere", "since": "2020-01-01T00:00:00+0000", "command": "x"}
    (out / LOCK_NAME).write_text(json.dumps(dead) + "\n" + " " * 200)  # longer than ours
    with OutputLock(out) as lock:
        assert lock.took_over_from == dead
        assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()  # no leftover tail


def test_garbled_stale_lock_file_is_taken_over(tmp_path):
    (tmp_path / LOCK_NAME).write_bytes(b"\xffnot json")
    with OutputLock(tmp_path) as lock:
        assert "raw" in lock.took_over_from


def test_second_lock_in_the_same_process_is_refused(tmp_path):
    with OutputLock(tmp_path):
        with pytest.raises(LockedError, match=f"pid {os.getpid()}"):
            OutputLock(tmp_path).acquire()


def test_release_survives_a_hand_removed_lock_file(tmp_path):
    lock = OutputLock(tmp_path).acquire()
    (tmp_path / LOCK_NAME).unlink()
    lock.release()
    assert not lock.locked
    with pytest.raises(RuntimeError, match="acquired twice"):
        with OutputLock(tmp_path) as again:
            again.acquire()


def test_a_holder_aborted_as_jax_does_leaves_a_stale_lock_taken_over_with_a_line(tmp_path):
    """Issue 27: SIGSTOP of process 1 made process 0 hang until JAX's heartbeat timeout, then JAX
    aborted it (a fatal log, SIGABRT: no Python code runs, the ``.lock`` file stays). The kernel
    drops the flock of a dead process, so the file is a stale lock: the next run takes it over and
    says so (the CLI prints "took over a stale lock of pid ..."; test_a_killed_holder_... for kill -9)."""
    out = tmp_path / "out"
    script = HOLDER.replace("sys.stdin.read()\n", "import os; os.abort()\n")
    proc = subprocess.run(
        [sys.executable, "-c", script, str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        timeout=60,
    )
    assert proc.returncode == -signal.SIGABRT and (out / LOCK_NAME).exists()
    dead = read_holder(out)
    with OutputLock(out) as lock:
        assert lock.took_over_from == dead and dead["pid"] != os.getpid()
