"""Several workers on one search (issue 33, item 4): worker processes sharing ``--out`` and a
storage (Optuna's journal file; a real PostgreSQL server), each claiming a batch at a time, a
killed worker's batch continued by the next claim.

What "the same as one worker's" means here: the search samples at random (``sampler =
"random"``, seeded per batch), so a batch's trials do not depend on which batches are still
running; the batches are asked in order under the directory's lock, so the trial numbers are
those of one worker too. Only the order in which the batches finish (and which worker trains
which) differs, and ``trials.csv`` is written in batch order: it is byte for byte the one
worker's. (TPE past its startup trials asks with the running trials as liars, so its later
asks depend on that order: that is the one difference several workers make.)
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

optuna = pytest.importorskip("optuna")

from test_tune import tiny_text, write  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow


def _tune(spec: Path, out: Path, *flags: str, cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("XLA_FLAGS", None)
    return subprocess.Popen(
        [sys.executable, "-m", "aero_jax.tune", str(spec), "--out", str(out), "--no-plots", *flags],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _finish(proc: subprocess.Popen, timeout: float = 900) -> tuple[int, str]:
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The tiny search (2 batches x 2 trials x 1 seed), one process, SQLite in --out."""
    tmp = tmp_path_factory.mktemp("one")
    spec = write(tmp, tiny_text())
    code, err = _finish(_tune(spec, tmp / "out", cwd=tmp))
    assert code == 0, err
    return spec, tmp / "out"


def _wait_for(paths, procs, timeout: float = 600) -> None:
    deadline = time.monotonic() + timeout
    while not all(p.exists() for p in paths):
        assert time.monotonic() < deadline, f"timed out waiting for {paths}"
        for proc in procs:
            assert proc.poll() is None, proc.communicate()[1]
        time.sleep(0.1)


def _same_results(out: Path, ref: Path) -> None:
    assert (out / "trials.csv").read_bytes() == (ref / "trials.csv").read_bytes()
    assert (out / "best.toml").read_text().replace(str(out), "OUT") == (ref / "best.toml").read_text().replace(
        str(ref), "OUT"
    )


def _holder_pid(bdir: Path) -> int:
    import json

    return int(json.loads((bdir / ".lock").read_text())["pid"])


def test_two_workers_on_a_journal_file_and_a_kill(reference, tmp_path):
    spec, ref = reference
    journal = f"journal:{tmp_path / 'journal.log'}"
    out = tmp_path / "out"
    a = _tune(spec, out, "--worker", "--storage", journal, cwd=tmp_path)
    _wait_for([out / "search.json"], [a])
    b = _tune(spec, out, "--worker", "--storage", journal, cwd=tmp_path)
    # Both batches claimed (asked, their trials.json written), both workers compiling: kill the
    # holder of batch 1. The other trains its own, then claims the dead one's and trains it.
    _wait_for([out / "batch_000" / "trials.json", out / "batch_001" / "trials.json"], [a, b])
    victim = _holder_pid(out / "batch_000")
    killed, survivor = (a, b) if victim == a.pid else (b, a)
    os.kill(victim, signal.SIGKILL)
    killed.wait()
    code, err = _finish(survivor)
    assert code == 0, err
    assert "batch 1: taking over from pid" in err and err.count("batch 1/2:") == 1, err
    assert not (out / "optuna.db").exists()  # the study is in the journal
    _same_results(out, ref)


def _postgres_bin(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    candidates = sorted(Path("/usr/lib/postgresql").glob(f"*/bin/{name}"))
    return str(candidates[-1]) if candidates else None


@pytest.fixture
def postgres():
    """A PostgreSQL server on 127.0.0.1 in a temporary directory (Debian's package: .ci/run
    installs it), stopped after the test; the URL of its ``postgres`` database."""
    initdb, pg_ctl = _postgres_bin("initdb"), _postgres_bin("pg_ctl")
    if not initdb or not pg_ctl:
        pytest.skip("PostgreSQL is not installed (initdb/pg_ctl not found; apt-get install postgresql)")
    pytest.importorskip("psycopg", reason="the PostgreSQL driver is not installed (pip install 'aero_jax[tune]')")
    prefix = []
    if os.geteuid() == 0:  # initdb refuses to run as root: the package's postgres user runs the server
        try:
            import pwd

            user = pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("running as root without a postgres user: initdb refuses root")
        prefix = ["runuser", "-u", "postgres", "--"]
    work = Path(tempfile.mkdtemp(prefix="aero_pg_", dir="/tmp"))  # traversable by the postgres user
    if prefix:
        os.chown(work, user.pw_uid, user.pw_gid)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    data = work / "data"
    subprocess.run(
        [*prefix, initdb, "-D", str(data), "-U", "aero", "--auth=trust", "-E", "UTF8"], check=True, capture_output=True
    )
    subprocess.run(
        [
            *prefix,
            pg_ctl,
            "-D",
            str(data),
            "-o",
            f"-k {work} -p {port} -h 127.0.0.1",
            "-l",
            str(work / "log"),
            "-w",
            "start",
        ],
        check=True,
        capture_output=True,
    )
    try:
        yield f"postgresql://aero@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*prefix, pg_ctl, "-D", str(data), "-m", "immediate", "-w", "stop"], capture_output=True)
        shutil.rmtree(work, ignore_errors=True)


def test_two_workers_on_a_postgresql_server(reference, tmp_path, postgres, monkeypatch, capsys):
    spec, ref = reference
    out = tmp_path / "out"
    a = _tune(spec, out, "--worker", "--storage", postgres, cwd=tmp_path)
    _wait_for([out / "search.json"], [a])
    b = _tune(spec, out, "--worker", "--storage", postgres, cwd=tmp_path)
    (code_a, err_a), (code_b, err_b) = _finish(a), _finish(b)
    assert code_a == code_b == 0, err_a + err_b
    both = err_a + err_b
    assert both.count("batch 1/2:") == 1 and both.count("batch 2/2:") == 1, both  # each batch trained once
    _same_results(out, ref)
    # The study is in the server: a resume (one process: this one, the command's main, as a resume
    # is about the storage, not about processes) finds it through search.json's record.
    from aero_jax.tune import cli

    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # main sets the host devices in it: put back
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    code = cli.main([str(spec), "--out", str(out), "--no-plots", "--resume", "--storage", postgres])
    err = capsys.readouterr().err
    assert code == 0 and "batch 1/2" not in err and "batch 2/2" not in err, err
    assert "done: 4 trials" in err, err  # its lines were captured: it spoke, and named no batch trained
    _same_results(out, ref)
