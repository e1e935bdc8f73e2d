"""Several processes: two ``jax.distributed`` processes on 127.0.0.1 (2 CPU devices each, gloo)
train a tiny sweep, are stopped after the first checkpoint, resume, and write a metrics.npz
equal bit for bit to that of one process with the same 4 devices. Also the one-line errors of
the multi-process flags, which need no second process.
"""

from __future__ import annotations

import errno
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from aero_jax.sweep import cli, parallel

# conftest's tiny sweep (sweep_toml) with SB3's network and the arms baseline and baseline+norm:
# 2 x 2 runs, two chunks of one iteration unless a test says otherwise.
SHAPE = dict(hidden=None, arms="norm")
TIMEOUT_S = 240  # per launch; a hung collective fails the test instead of hanging it


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices: int) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "OMPI_", "JAX_COORDINATOR", "AERO_JAX_"))}
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices} --xla_cpu_multi_thread_eigen=false"
    env["JAX_PLATFORMS"] = "cpu"
    return env


def _launch(args: list[str], processes: int, tmp: Path, tag: str, extra_env: dict | None = None) -> list[int]:
    """Run ``python -m aero_jax.sweep ARGS`` as ``processes`` processes; their exit codes."""
    return _wait(_start(args, processes, tmp, tag, extra_env), tmp, tag)


def _start(args: list[str], processes: int, tmp: Path, tag: str, extra_env: dict | None = None) -> list:
    """Start ``python -m aero_jax.sweep ARGS`` as ``processes`` processes (output in ``TAG.I.log``)."""
    port = _free_port()
    procs = []
    for i in range(processes):
        env = {**_env(4 // processes), **(extra_env or {})}
        flags = (
            []
            if processes == 1
            else ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes), "--process-id", str(i)]
        )
        with open(tmp / f"{tag}.{i}.log", "w") as log:
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "aero_jax.sweep", *args, *flags],
                    env=env,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            )
    return procs


def _wait(procs: list, tmp: Path, tag: str) -> list[int]:
    """The exit codes of :func:`_start`'s processes; all killed and the test failed at the timeout."""
    codes = []
    try:
        for p in procs:
            codes.append(p.wait(timeout=TIMEOUT_S))
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()
        pytest.fail(f"{tag}: timed out after {TIMEOUT_S} s; logs:\n" + _logs(tmp, tag, len(procs)))
    return codes


def _logs(tmp: Path, tag: str, processes: int) -> str:
    return "\n".join(f"--- process {i}\n" + (tmp / f"{tag}.{i}.log").read_text()[-3000:] for i in range(processes))


@pytest.mark.slow
def test_two_processes_stop_resume_and_match_one_process(tmp_path, sweep_toml):
    sweep = sweep_toml.write(tmp_path, name="tiny.toml", **SHAPE)
    out = tmp_path / "two"
    # One process with the same 4 devices, uninterrupted, beside the two (each of the three
    # spends most of its time single-threaded: imports, tracing, XLA's compile).
    one = tmp_path / "one"
    alone = _start([str(sweep), "--out", str(one)], 1, tmp_path, "one")
    try:
        _stop_and_resume(tmp_path, sweep, out)
        assert _wait(alone, tmp_path, "one") == [0], _logs(tmp_path, "one", 1)
    finally:
        for p in alone:
            if p.poll() is None:
                p.kill()
                p.wait()

    a, b = np.load(one / "metrics.npz"), np.load(out / "metrics.npz")
    assert sorted(a.files) == sorted(b.files)
    assert b["final_deviation"].shape == (2, 2)  # not 8 rows: the final evaluation is not gathered again
    for key in a.files:  # bytes: NaN (a rise time never reached) compares equal to itself
        assert (a[key].dtype, a[key].shape) == (b[key].dtype, b[key].shape), key
        assert a[key].tobytes() == b[key].tobytes(), key


def _stop_and_resume(tmp_path: Path, sweep: Path, out: Path) -> None:
    """Two processes train ``sweep`` into ``out``, stopped after the first of its two chunks, then
    resume it to the end."""
    # Two processes, stopped after the first of two chunks: process 0 committed the checkpoint.
    codes = _launch([str(sweep), "--out", str(out)], 2, tmp_path, "stop", {cli.STOP_ENV: "1"})
    assert codes == [cli.EXIT_STOPPED] * 2, _logs(tmp_path, "stop", 2)
    logs = _logs(tmp_path, "stop", 2)
    assert (out / "checkpoint" / "latest.json").is_file(), logs
    assert not (out / "metrics.npz").exists() and not (out / ".lock").exists(), logs
    assert sorted(p.name for p in (out / "checkpoint").iterdir()) == ["latest.json", "step_000001"], logs

    # Both resume from it and finish; only process 0 writes (and prints the table).
    codes = _launch([str(sweep), "--out", str(out), "--resume"], 2, tmp_path, "resume")
    assert codes == [0, 0], _logs(tmp_path, "resume", 2)
    logs = _logs(tmp_path, "resume", 2)
    resumed, other = (tmp_path / "resume.0.log").read_text(), (tmp_path / "resume.1.log").read_text()
    assert "resuming at group 1/1, iteration 1/2" in resumed and "2 processes" in resumed, logs
    assert "| Method |" in resumed and "| Method |" not in other, logs  # only process 0 prints the table
    assert "[tiny]" not in other, logs  # nor progress lines
    assert (out / "checkpoint" / "latest.json").is_file() and (out / "manifest.json").is_file(), (
        logs
    )  # the final state kept


def _kill_process_1(tmp: Path, sweep: Path, out: Path, when, heartbeat_s: int) -> tuple[int, float, str]:
    """Launch two processes on ``sweep``; SIGKILL process 1 once ``when(checkpoint dir)`` is true.

    Returns process 0's exit code, the seconds it lived after the kill, and its log."""
    import signal
    import time

    port = _free_port()
    procs, logs = [], []
    for i in range(2):
        logs.append(open(tmp / f"kill.{i}.log", "w"))
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "aero_jax.sweep",
                    str(sweep),
                    "--out",
                    str(out),
                    "--coordinator",
                    f"127.0.0.1:{port}",
                    "--num-processes",
                    "2",
                    "--process-id",
                    str(i),
                    "--heartbeat-timeout",
                    str(heartbeat_s),
                ],
                env=_env(2),
                stdout=logs[i],
                stderr=subprocess.STDOUT,
            )
        )
    try:
        deadline = time.time() + TIMEOUT_S
        while not ((out / "checkpoint").is_dir() and when(out / "checkpoint")):
            assert time.time() < deadline and procs[0].poll() is None, _logs(tmp, "kill", 2)
            time.sleep(0.002)
        procs[1].send_signal(signal.SIGKILL)
        killed_at = time.time()
        code = procs[0].wait(timeout=TIMEOUT_S)
        waited = time.time() - killed_at
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
        for log in logs:
            log.close()
    return code, waited, (tmp / "kill.0.log").read_text()


def _resume_to_the_end(tmp: Path, sweep: Path, out: Path) -> None:
    assert not (out / ".lock").exists()
    codes = _launch([str(sweep), "--out", str(out), "--resume"], 2, tmp, "after")
    assert codes == [0, 0], _logs(tmp, "after", 2)
    assert (out / "manifest.json").is_file() and (out / "checkpoint" / "latest.json").is_file()  # the final state kept


@pytest.mark.slow
def test_a_killed_process_stops_the_others_at_once(tmp_path, sweep_toml):
    # Process 1 is killed (SIGKILL) while the group trains; process 0's next collective fails.
    # It must say so in one line and exit 1 at once (not wait ~100 s in jax.distributed's
    # shutdown barrier and abort) and release the lock. (That --resume finishes after a kill is
    # the next test's, where the kill also leaves orbax's temporary directory behind.)
    # Two chunks of 12 iterations (about 1.5 s of training each here), so that the kill, 0.3 s
    # after the first checkpoint, lands in training: a kill during a save is the next test's.
    import time

    sweep = sweep_toml.write(tmp_path, name="longer.toml", total_timesteps=49152, chunk_iterations=12, **SHAPE)
    out = tmp_path / "killed"

    def in_training(ckpt: Path) -> bool:
        if not (ckpt / "latest.json").is_file():
            return False
        time.sleep(0.3)  # past the barrier after the save, into the next chunk's training
        return True

    code, waited, text = _kill_process_1(tmp_path, sweep, out, in_training, heartbeat_s=20)
    errors = [line for line in text.splitlines() if line.startswith("error:")]
    assert code == 1 and waited < 15, _logs(tmp_path, "kill", 2)  # the heartbeat would take 20 s
    assert len(errors) == 1 and "lost each other" in errors[0] and "--resume" in errors[0], text[-3000:]
    assert "Traceback" not in text and "Check failure" not in text, text[-3000:]
    assert not (out / ".lock").exists() and (out / "checkpoint" / "latest.json").is_file()


@pytest.mark.slow
def test_a_process_killed_during_a_save_ends_the_others_at_the_heartbeat_and_resume_finishes(tmp_path, sweep_toml):
    # Process 1 is killed just after process 0 began writing the second checkpoint (its orbax
    # temporary directory appeared). Where the kill falls in orbax's barriers (coordination
    # service, not gloo), process 0 learns of it only at the heartbeat timeout (5 s here): then
    # our one line (exit 1) or JAX's own termination (SIGABRT, a fatal log) ends it, whichever
    # comes first. Either way within the timeout plus a margin, and the last committed checkpoint
    # resumes to the end. (CI once hit this window in the test above, with the default 100 s.)
    import time

    sweep = sweep_toml.write(tmp_path, name="tiny.toml", total_timesteps=6144, **SHAPE)  # 3 chunks
    out = tmp_path / "killed"

    def in_second_save(ckpt: Path) -> bool:
        if not any("step_000002" in p.name for p in ckpt.iterdir()):
            return False
        time.sleep(0.02)  # into orbax's barriers (0 here often still meets process 1 in a gather)
        return True

    code, waited, text = _kill_process_1(tmp_path, sweep, out, in_second_save, heartbeat_s=5)
    assert code in (1, -6) and waited < 25, (code, waited, _logs(tmp_path, "kill", 2))
    if code == 1:
        errors = [line for line in text.splitlines() if line.startswith("error:")]
        assert len(errors) == 1 and "lost each other" in errors[0], text[-3000:]
    else:
        assert "Terminating process because the JAX distributed service detected fatal errors" in text, text[-3000:]
    _resume_to_the_end(tmp_path, sweep, out)


@pytest.mark.parametrize(
    "raised, processes, needle",
    [
        (TimeoutError("Timed out while waiting for async_commit_complete barrier."), 2, "lost each other"),
        (RuntimeError("INTERNAL: Gloo: Connection closed by peer [127.0.0.1]:4711"), 2, "lost each other"),
        (OSError(errno.ENOSPC, "No space left on device", "metrics.npz"), 2, "(the disk is full)"),
        (TimeoutError("Timed out while waiting for async_commit_complete barrier."), 1, "Timed out while"),
    ],
)
def test_a_failure_in_training_is_one_line_and_with_several_processes_ends_this_one_at_once(
    tmp_path, capsys, monkeypatch, raised, processes, needle
):
    # Several processes are faked (no second process): a failure must not return through Python's
    # exit, whose jax.distributed shutdown barrier waits for peers that are dead or waiting for
    # this process in a collective (with a dead peer: ~100 s, then a fatal abort). orbax's
    # barrier raises TimeoutError (an OSError) when it loses a peer: that too is "lost each other".
    from aero_jax.sweep import runner

    monkeypatch.setattr(parallel, "process_count", lambda: processes)
    monkeypatch.setattr(parallel, "gather_codes", lambda code: [code] * processes)
    monkeypatch.setattr(runner, "run_sweep", lambda *a, **k: (_ for _ in ()).throw(raised))

    def exit_now(code):
        raise SystemExit(("exited at once", code))

    monkeypatch.setattr(cli, "_exit_now", exit_now)
    out = tmp_path / "out"
    if processes > 1:
        with pytest.raises(SystemExit) as stopped:
            cli.main(["smoke", "--out", str(out)])
        assert stopped.value.code == ("exited at once", 1)
    else:
        assert cli.main(["smoke", "--out", str(out)]) == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and needle in err[0], err
    assert not (out / ".lock").exists()


@pytest.mark.parametrize(
    "argv, env, needle",
    [
        (["--num-processes", "2"], {}, "without --coordinator, --process-id"),
        (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], {}, "out of range"),
        (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], {}, "HOST:PORT"),
        (["--coordinator", "h:0", "--num-processes", "2", "--process-id", "0"], {}, "HOST:PORT"),
        (["--num-processes", "2"], {"AERO_JAX_DISTRIBUTED": "0"}, "AERO_JAX_DISTRIBUTED=0"),
        ([], {"AERO_JAX_DISTRIBUTED": "yes"}, "AERO_JAX_DISTRIBUTED='yes'"),
        ([], {cli.STOP_ENV: "0"}, cli.STOP_ENV),
    ],
)
def test_bad_distributed_settings_are_one_line_errors(tmp_path, capsys, monkeypatch, argv, env, needle):
    for k in ("AERO_JAX_DISTRIBUTED", cli.STOP_ENV, "SLURM_JOB_ID", "OMPI_MCA_orte_hnp_uri"):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    out = tmp_path / "out"
    assert cli.main(["smoke", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and needle in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_cluster_detection_and_precedence():
    slurm = {
        "SLURM_JOB_ID": "7",
        "SLURM_STEP_NODELIST": "n[01-02]",
        "SLURM_NTASKS": "2",
        "SLURM_PROCID": "1",
        "SLURM_LOCALID": "0",
    }
    assert parallel.detected_cluster(slurm) == ("SLURM", 2)
    assert parallel.detected_cluster({**slurm, "SLURM_NTASKS": "1"}) is None  # one task: no coordinator
    assert (
        parallel.detected_cluster({k: v for k, v in slurm.items() if k != "SLURM_STEP_NODELIST"}) is None
    )  # sbatch, not srun
    assert parallel.detected_cluster(
        {"OMPI_MCA_orte_hnp_uri": "1.0;tcp://10.0.0.1:1", "OMPI_COMM_WORLD_SIZE": "4"}
    ) == ("Open MPI", 4)
    # SLURM: everything left to JAX's detection; a flag overrides what it would detect.
    s = parallel.distributed_setup(env=slurm)
    assert s.initialize_kwargs() == {} and "SLURM" in s.how and parallel.expected_process_count(s, slurm) == 2
    assert parallel.distributed_setup("h:5", env=slurm).initialize_kwargs() == {"coordinator_address": "h:5"}
    assert parallel.distributed_setup(env={**slurm, "AERO_JAX_DISTRIBUTED": "0"}) is None
    flags = parallel.distributed_setup("10.0.0.1:1234", 3, 2, env={})
    assert flags.initialize_kwargs() == {"coordinator_address": "10.0.0.1:1234", "num_processes": 3, "process_id": 2}
    assert parallel.distributed_setup("h:1", 1, 0, env={}) is None  # one process of one
    assert parallel.distributed_setup(env={}) is None
    assert parallel.distributed_setup(env={"AERO_JAX_DISTRIBUTED": "1"}).initialize_kwargs() == {}
    with pytest.raises(parallel.DistributedError, match="out of range"):
        parallel.distributed_setup(num_processes=2, process_id=5, env=slurm)


def test_a_gloo_allgather_failure_from_to_host_is_the_one_line_and_releases_the_lock(tmp_path, capsys, monkeypatch):
    """Issue 27: kill -9 of process 1 surfaced once in 3 runs as ``ValueError: UNKNOWN: Gloo
    AllGather failed ... Connection reset by peer`` from ``parallel.to_host``'s all-gather, which
    the CLI did not catch (a traceback, then 85 s and a SIGABRT). Two processes are faked: the
    agreement's all-gather answers, the next one fails as gloo's did."""
    import jax
    from jax.experimental import multihost_utils

    from aero_jax.sweep import runner

    calls = []

    def allgather(x, tiled=False):
        calls.append(x)
        if len(calls) == 1:  # the start-up agreement: both processes say "fresh"
            return np.zeros(2, np.int32)
        raise ValueError(
            "UNKNOWN: Gloo AllGather failed: [../third_party/gloo/gloo/transport/tcp/pair.cc:534] "
            "Read error [127.0.0.1]:4711: Connection reset by peer"
        )

    monkeypatch.setattr(jax, "process_count", lambda: 2)
    monkeypatch.setattr(multihost_utils, "process_allgather", allgather)
    monkeypatch.setattr(runner, "run_sweep", lambda *a, **k: parallel.gather_codes(0))

    def exit_now(code):
        raise SystemExit(("exited at once", code))

    monkeypatch.setattr(cli, "_exit_now", exit_now)
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as stopped:
        cli.main(["smoke", "--out", str(out)])
    assert stopped.value.code == ("exited at once", 1)
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and "lost each other" in err[0] and "Gloo AllGather failed" in err[0], err
    assert not (out / ".lock").exists()


def test_every_collective_failure_is_peer_lost(monkeypatch):
    import jax
    from jax.experimental import multihost_utils

    def fail(*a, **k):
        raise ValueError("UNKNOWN: Gloo AllGather failed: Connection reset by peer")

    monkeypatch.setattr(jax, "process_count", lambda: 2)
    monkeypatch.setattr(multihost_utils, "process_allgather", fail)
    monkeypatch.setattr(multihost_utils, "sync_global_devices", fail)
    with pytest.raises(parallel.PeerLost, match="Gloo AllGather failed"):
        parallel.gather_codes(0)
    with pytest.raises(parallel.PeerLost, match="barrier"):
        parallel.barrier("x")
