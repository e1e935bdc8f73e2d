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
    one = subprocess.run(
        [sys.executable, "-m", "aero_jax.tune", str(spec), "--out", str(tmp_path / "one"), "--no-plots"],
        env=_env(2),
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert one.returncode == 0, one.stderr
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "aero_jax.tune",
                str(spec),
                "--out",
                str(tmp_path / "two"),
                "--no-plots",
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ],
            env=_env(1),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    results = [p.communicate(timeout=TIMEOUT_S) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(r[1][-3000:] for r in results)
    assert "batch 1/1" in results[0][1] and "[tune" not in results[1][1]  # process 0 speaks and writes
    assert (tmp_path / "two" / "trials.csv").read_bytes() == (tmp_path / "one" / "trials.csv").read_bytes()
