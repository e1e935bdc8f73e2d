"""One batch of a search as a program over two processes (issue 33, item 4), as the sweep runs
over several hosts: ``--coordinator`` (SLURM and Open MPI launches are detected the same way);
process 0 asks, tells and writes, both train. Two processes of one device each lay the runs out
as one process of two devices does, so the search's numbers are the same, byte for byte."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

optuna = pytest.importorskip("optuna")

from test_tune import tiny_text, write  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_S = 900


def _env(devices: int) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "OMPI_", "JAX_COORDINATOR", "AERO_JAX_"))}
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices} --xla_cpu_multi_thread_eigen=false"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = str(ROOT)
    return env


@pytest.mark.slow
def test_one_batch_over_two_processes_matches_one_process(tmp_path):
    spec = write(tmp_path, tiny_text(search="trials = 2"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # The one-process search runs beside the two-process one: independent, and each process
    # spends most of its time single-threaded (imports, tracing, XLA's compile). Their output
    # goes to files, so that no full pipe holds one back while the test waits on another.
    one_cmd = [sys.executable, "-m", "aero_jax.tune", str(spec), "--out", str(tmp_path / "one"), "--no-plots"]
    two_flags = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    launches = [(one_cmd, _env(2))] + [
        (
            [*one_cmd[:5], str(tmp_path / "two"), "--no-plots", *two_flags, "--process-id", str(i)],
            _env(1),
        )
        for i in range(2)
    ]
    logs = [tmp_path / name for name in ("one.log", "two.0.log", "two.1.log")]
    procs = []
    try:
        for (cmd, env), log in zip(launches, logs):
            with open(log, "w") as fh:
                procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=fh, text=True))
        codes = [p.wait(timeout=TIMEOUT_S) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    one_err, *results = (log.read_text() for log in logs)
    assert codes[0] == 0, one_err
    assert codes[1:] == [0, 0], "\n".join(r[-3000:] for r in results)
    assert "batch 1/1" in results[0] and "[tune" not in results[1]  # process 0 speaks and writes
    assert (tmp_path / "two" / "trials.csv").read_bytes() == (tmp_path / "one" / "trials.csv").read_bytes()
