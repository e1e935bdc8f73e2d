"""#37 item 7: a full disk during orbax's save was the commands' one line and 273 lines of
orbax's absl tracebacks and tensorstore's "Event loop is closed" around it; ``orbax_save`` now
holds them back (a stand-in orbax logs and prints as the real one did on a full tmpfs)."""

from __future__ import annotations

import errno
import logging
import sys

import numpy as np
import pytest

from aero_jax.store import checkpointer


class _Records(logging.Handler):
    def __init__(self):
        super().__init__()
        self.records = []

    def emit(self, record):
        self.records.append(record)


@pytest.fixture
def absl_records(monkeypatch):
    logger = logging.getLogger("absl")
    handler = _Records()
    logger.addHandler(handler)
    monkeypatch.setattr(sys, "excepthook", sys.excepthook)  # restored after the test
    yield handler.records
    logger.removeHandler(handler)
    assert not any(isinstance(f, checkpointer._OrbaxNoise) for f in logger.filters)  # taken off again


def _noisy_orbax(fail: bool):
    class Noisy:
        def save(self, *args, **kwargs):
            try:
                raise ValueError("RESOURCE_EXHAUSTED: Error writing local file: No space left on device")
            except ValueError:
                logging.getLogger("absl").error(
                    "[thread=np_type_handler] _SignalingThread.run() raised an exception", exc_info=True
                )
            sys.stderr.write("Traceback (most recent call last):\n  ...\nRuntimeError: Event loop is closed\n")
            if fail:
                raise ValueError("RESOURCE_EXHAUSTED: No space left on device [OS error: 28]")

        def wait_until_finished(self):
            pass

        def close(self):
            sys.stderr.write("Traceback (most recent call last):\nRuntimeError: Event loop is closed\n")

    return Noisy


def test_a_full_disk_is_one_exception_and_nothing_on_stderr(tmp_path, monkeypatch, capsys, absl_records):
    monkeypatch.setattr(checkpointer, "orbax_checkpointer", _noisy_orbax(fail=True))
    with pytest.raises(OSError) as err:
        checkpointer.orbax_save(tmp_path / "step_1", {"a": np.zeros(2, np.float32)})
    assert err.value.errno == errno.ENOSPC and "No space left on device" in str(err.value)
    assert capsys.readouterr().err == ""
    assert absl_records == []
    print("the command's one line", file=sys.stderr)  # stderr is the real one again
    assert capsys.readouterr().err == "the command's one line\n"


def test_a_successful_save_lets_what_it_held_through(tmp_path, monkeypatch, capsys, absl_records):
    monkeypatch.setattr(checkpointer, "orbax_checkpointer", _noisy_orbax(fail=False))
    checkpointer.orbax_save(tmp_path / "step_1", {"a": np.zeros(2, np.float32)})
    assert "Event loop is closed" in capsys.readouterr().err  # nothing of a save that worked is lost
    assert [r.levelno for r in absl_records] == [logging.ERROR]
    assert not any(isinstance(f, checkpointer._OrbaxNoise) for f in logging.getLogger("absl").filters)


_DOUBLE_CTRL_C = """
import atexit, os, runpy, signal, sys, time
from aero_jax.sweep import cli

def second_ctrl_c():  # arrives while Python runs its exit handlers (orbax's, JAX's)
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.2)

atexit.register(second_ctrl_c)

def first_ctrl_c(args, session):
    raise KeyboardInterrupt

cli._train = first_ctrl_c
sys.argv = ["python -m aero_jax.sweep", "smoke", "--out", sys.argv[1]]
runpy.run_module("aero_jax.sweep", run_name="__main__")
"""


def test_a_second_ctrl_c_during_the_exit_is_ignored(tmp_path):
    """#37 item 7: "Exception ignored in atexit callback ... KeyboardInterrupt" after the one line."""
    import os
    import subprocess

    done = subprocess.run(
        [sys.executable, "-c", _DOUBLE_CTRL_C, str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    assert done.returncode == 130, done.stderr
    assert "interrupted" in done.stderr and "Exception ignored" not in done.stderr, done.stderr
    assert "Traceback" not in done.stderr, done.stderr
