"""Verified checkpoints, policies and atomic writes (issue 17): every fault is injected for real."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from aero_jax.learner import policy_files
from aero_jax.learner.policy_files import load_policy, read_policies_index, save_policies
from aero_jax.store import checkpointer as checkpoint
from aero_jax.store import files
from aero_jax.store.checkpointer import Checkpointer, CheckpointError, CheckpointWarning
from aero_jax.store.files import atomic_savez, atomic_write_json, atomic_write_text

REPO = Path(__file__).resolve().parent.parent


def _tree(k: int) -> dict:
    """A small pytree whose every array depends on ``k`` (so steps differ everywhere)."""
    return {
        "big": np.arange(20_000, dtype=np.float64) * (k + 1),
        "nest": {"w": np.full((3, 4), k, np.float32), "i": np.array([k, -k], np.int32)},
    }


def _same(a, b) -> bool:
    return (
        all(np.array_equal(a[k], b[k]) for k in ("big",))
        and np.array_equal(a["nest"]["w"], b["nest"]["w"])
        and np.array_equal(a["nest"]["i"], b["nest"]["i"])
    )


@pytest.fixture
def ck(tmp_path):
    """A checkpointer with steps 1 and 2 saved (step 2 latest)."""
    c = Checkpointer(tmp_path / "checkpoint")
    for k in (1, 2):
        c.save(k, _tree(k), {"group": 0, "chunk": k, "config_hash": "abc"})
    return c


def _largest_file(step_dir: Path) -> Path:
    files = [p for p in step_dir.rglob("*") if p.is_file() and p.name != checkpoint.CHECKSUMS]
    return max(files, key=lambda p: p.stat().st_size)


def _no_orbax(monkeypatch):
    """Make any orbax access fail the test: verification must come first."""

    def boom():
        raise AssertionError("orbax was asked to read a checkpoint that fails its checksums")

    monkeypatch.setattr(checkpoint, "orbax_checkpointer", boom)


# --------------------------------------------------------------------------------------
# Checkpointer
# --------------------------------------------------------------------------------------


def test_roundtrip_is_bit_identical_and_keeps_the_previous_step(ck):
    tree, meta = ck.restore(_tree(0))
    assert _same(tree, _tree(2)) and meta["chunk"] == 2 and meta["step"] == 2
    assert ck.latest() == {"group": 0, "chunk": 2, "config_hash": "abc", "step": 2, "path": "step_000002"}
    assert sorted(p.name for p in ck.directory.glob("step_*")) == ["step_000001", "step_000002"]
    ck.save(3, _tree(3), {"group": 0, "chunk": 3})
    assert sorted(p.name for p in ck.directory.glob("step_*")) == ["step_000002", "step_000003"]
    manifest = json.loads((ck.directory / "step_000003" / checkpoint.CHECKSUMS).read_text())
    assert manifest["meta"]["chunk"] == 3 and manifest["files"]


def test_a_checkpoint_of_an_older_layout_restores_into_todays_with_defaults(tmp_path):
    """A tree that gained a field (a dataclass with a new leaf, a new dict key): a step written
    without them, as the older code wrote it, restores through ``restore(like(meta))`` into
    :func:`without_paths`, and :func:`fill_paths` gives today's types with the defaults where it
    had nothing; a step of today's layout restores as it is."""
    from flax import struct

    @struct.dataclass
    class Now:
        a: np.ndarray
        added: np.ndarray

    today = {
        "s": Now(a=np.zeros(3, np.float32), added=np.zeros(2, np.int32)),
        "m": {"x": np.zeros(4), "y": np.zeros(1)},
    }
    c = Checkpointer(tmp_path / "checkpoint")
    c.save(1, {"s": {"a": np.arange(3, dtype=np.float32)}, "m": {"x": np.arange(4.0)}}, {"layout_of_test": 1})
    absent = ("s.added", "m.y")
    like = lambda meta: checkpoint.without_paths(today, absent) if meta.get("layout_of_test") == 1 else today
    tree, meta = c.restore(like)
    defaults = {
        "s": Now(a=np.zeros(3, np.float32), added=np.full(2, -1, np.int32)),
        "m": {"x": np.zeros(4), "y": np.full(1, np.nan)},
    }
    got = checkpoint.fill_paths(tree, defaults)
    assert isinstance(got["s"], Now) and got["s"].a.tolist() == [0.0, 1.0, 2.0] and got["s"].added.tolist() == [-1, -1]
    assert got["m"]["x"].tolist() == [0.0, 1.0, 2.0, 3.0] and np.isnan(got["m"]["y"]).all()
    with pytest.raises(CheckpointError, match="orbax could not restore"):  # without the layout: refused
        c.restore(today)
    c.save(2, defaults, {"layout_of_test": 2})
    tree, _ = c.restore(like)
    assert isinstance(tree["s"], Now) and tree["s"].added.tolist() == [-1, -1]


@pytest.mark.parametrize("n_bytes", [0, 16], ids=["one-bit", "16-bytes"])
def test_flipped_data_is_refused_before_orbax_reads(ck, monkeypatch, n_bytes):
    victim = _largest_file(ck.directory / "step_000002")
    data = bytearray(victim.read_bytes())
    if n_bytes == 0:
        data[len(data) // 2] ^= 0x01
    else:
        data[100 : 100 + n_bytes] = bytes(b ^ 0xFF for b in data[100 : 100 + n_bytes])
    victim.write_bytes(bytes(data))
    _no_orbax(monkeypatch)
    with pytest.raises(CheckpointError, match="sha256 differs") as err:
        ck.restore(_tree(0))
    assert str(victim) in str(err.value) and "\n" not in str(err.value)
    assert err.value.fallback == "step_000001" and "fallback=True" in str(err.value)


def test_fallback_restores_the_previous_intact_step_and_says_so(ck):
    victim = _largest_file(ck.directory / "step_000002")
    data = bytearray(victim.read_bytes())
    data[-5] ^= 0x80
    victim.write_bytes(bytes(data))
    with pytest.warns(CheckpointWarning, match="step_000001"):
        tree, meta = ck.restore(_tree(0), fallback=True)
    assert _same(tree, _tree(1))
    assert meta["chunk"] == 1 and meta["step"] == 1 and "sha256 differs" in meta["fallback_from"]


def test_no_intact_step_means_no_fallback(tmp_path, monkeypatch):
    c = Checkpointer(tmp_path / "ck")
    c.save(1, _tree(1), {"chunk": 1})
    victim = _largest_file(tmp_path / "ck" / "step_000001")
    victim.write_bytes(victim.read_bytes()[:-1] + b"\x00")
    with pytest.raises(CheckpointError, match="no older intact checkpoint") as err:
        c.restore(_tree(0), fallback=True)
    assert err.value.fallback is None


def test_truncated_data_file_is_a_checkpoint_error(ck, monkeypatch):
    victim = _largest_file(ck.directory / "step_000002")
    victim.write_bytes(victim.read_bytes()[:100])
    _no_orbax(monkeypatch)
    with pytest.raises(CheckpointError, match="bytes, .* expected"):
        ck.restore(_tree(0))


def test_missing_extra_and_zeroed_files_are_refused(ck, monkeypatch):
    step = ck.directory / "step_000002"
    _no_orbax(monkeypatch)
    victim = _largest_file(step)
    victim.write_bytes(bytes(victim.stat().st_size))  # zeroed, same size
    with pytest.raises(CheckpointError, match="sha256 differs"):
        ck.restore(_tree(0))
    (step / "stray").write_text("x")
    victim.unlink()
    with pytest.raises(CheckpointError, match="missing"):
        ck.restore(_tree(0))


def test_edited_chunk_in_latest_json_is_refused(ck, monkeypatch):
    pointer = ck.directory / "latest.json"
    obj = json.loads(pointer.read_text())
    obj["chunk"] = 0
    pointer.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    with pytest.raises(CheckpointError, match="'chunk' is 0, the step recorded 2"):
        ck.latest()
    with pytest.raises(CheckpointError, match="latest.json"):
        ck.restore(_tree(0))
    # the step itself is intact: the fallback restores it with its own record
    with pytest.warns(CheckpointWarning):
        tree, meta = ck.restore(_tree(0), fallback=True)
    assert _same(tree, _tree(2)) and meta["chunk"] == 2


def test_recomputed_pointer_hash_still_disagrees_with_the_step(ck, monkeypatch):
    """Someone edits chunk and recomputes latest.json's own hash: the step's record disagrees."""
    pointer = ck.directory / "latest.json"
    obj = json.loads(pointer.read_text())
    obj["chunk"] = 7
    obj.pop(checkpoint._SELF_KEY)
    obj[checkpoint._SELF_KEY] = checkpoint.sha256_bytes(checkpoint.canonical(obj))
    pointer.write_text(json.dumps(obj))
    _no_orbax(monkeypatch)
    with pytest.raises(CheckpointError, match="differs from the step's own record"):
        ck.restore(_tree(0))


@pytest.mark.parametrize(
    "content, match",
    [
        (b"", "empty"),
        (b'\xff\xfe{"path": 1}', "not UTF-8"),
        (b'{"path": ', "not valid JSON"),
        (b"[1, 2]", "JSON list, not an object"),
        (b'{"step": 2}', "has no 'path'"),
        (b'{"step": 2, "path": "../../etc"}', "not step_NNNNNN"),
    ],
)
def test_malformed_latest_json(ck, content, match):
    (ck.directory / "latest.json").write_bytes(content)
    with pytest.raises(CheckpointError, match=match):
        ck.latest()
    with pytest.raises(CheckpointError, match=match):
        ck.restore(_tree(0))
    with pytest.warns(CheckpointWarning):  # the newest step is intact and has its own record
        tree, meta = ck.restore(_tree(0), fallback=True)
    assert _same(tree, _tree(2)) and meta["step"] == 2


def test_latest_json_pointing_at_a_missing_step(ck):
    import shutil

    shutil.rmtree(ck.directory / "step_000002")
    with pytest.raises(CheckpointError, match="points at step_000002, which does not exist"):
        ck.latest()
    with pytest.warns(CheckpointWarning):
        tree, meta = ck.restore(_tree(0), fallback=True)
    assert _same(tree, _tree(1)) and meta["chunk"] == 1


def test_orbax_failure_after_the_checksums_pass_is_a_checkpoint_error(ck):
    """A truncated file whose manifest was (re)computed afterwards: orbax's error, wrapped."""
    step = ck.directory / "step_000002"
    victim = _largest_file(step)
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    record = json.loads((step / checkpoint.CHECKSUMS).read_text())["meta"]
    ck._commit(step, record)  # checksums now describe the damaged files
    with pytest.raises(CheckpointError, match="orbax could not restore it") as err:
        ck.restore(_tree(0))
    assert "step_000002" in str(err.value) and err.value.__cause__ is not None
    with pytest.warns(CheckpointWarning):
        tree, _ = ck.restore(_tree(0), fallback=True)
    assert _same(tree, _tree(1))


def test_orbax_event_loop_error_carries_its_cause(ck, monkeypatch):
    class Broken:
        def restore(self, *args):
            raise RuntimeError("Event loop is closed")

    monkeypatch.setattr(checkpoint, "orbax_checkpointer", Broken)
    with pytest.raises(CheckpointError, match="RuntimeError: Event loop is closed"):
        ck.restore(_tree(0))


def test_hash_keys_removed_from_latest_json_are_noticed(ck):
    pointer = ck.directory / "latest.json"
    obj = json.loads(pointer.read_text())
    for k in (checkpoint._SELF_KEY, checkpoint.MANIFEST_KEY):
        obj.pop(k)
    obj["chunk"] = 0
    pointer.write_text(json.dumps(obj))
    with pytest.raises(CheckpointError, match="lacks its 'pointer_sha256'"):
        ck.latest()


def test_a_non_writer_makes_only_the_orbax_save(ck):
    # Another process's part in a collective save: orbax's files, none of process 0's work.
    before = (ck.directory / "latest.json").read_bytes()
    ck.save(3, _tree(3), {"group": 0, "chunk": 3}, writer=False)
    step = ck.directory / "step_000003"
    assert step.is_dir() and any(step.iterdir())
    assert not (step / checkpoint.CHECKSUMS).exists()  # no checksums,
    assert (ck.directory / "latest.json").read_bytes() == before  # no pointer moved,
    assert (ck.directory / "step_000001").is_dir()  # nothing pruned


def test_a_non_writer_leaves_the_policies_to_process_0(tmp_path):
    params = {"log_std": np.zeros((1, 2), np.float32)}
    save_policies(tmp_path, params, ["a"], {"a": {"preset": "baseline", "overrides": {}}}, 2, (8,), writer=False)
    assert (tmp_path / (policy_files.POLICIES_DIR + ".tmp")).is_dir()  # orbax wrote (as process 0 would commit)
    assert not (tmp_path / policy_files.POLICIES_DIR).exists() and not (tmp_path / policy_files.POLICIES_INDEX).exists()


# --------------------------------------------------------------------------------------
# Policies
# --------------------------------------------------------------------------------------


@pytest.fixture
def policies(tmp_path):
    params = {
        "actor": {"Dense_0": {"kernel": np.arange(2 * 3 * 5, dtype=np.float32).reshape(2, 3, 5)}},
        "log_std": np.arange(2 * 3, dtype=np.float32).reshape(2, 3),
    }
    specs = {"baseline": {"preset": "baseline", "overrides": {}}, "other": {"preset": "baseline", "overrides": {}}}
    save_policies(tmp_path, params, ["baseline", "other"], specs, 3, (64, 64))
    return tmp_path


def test_policies_roundtrip(policies):
    pol = load_policy(policies, "other", 2)
    np.testing.assert_array_equal(pol.params["actor"]["Dense_0"]["kernel"], np.arange(25, 30))
    assert float(pol.params["log_std"]) == 5.0 and pol.hidden == (64, 64)
    assert read_policies_index(policies)["arms"] == ["baseline", "other"]
    assert (policies / "policies" / checkpoint.CHECKSUMS).is_file()


def test_policies_flipped_byte_is_refused(policies, monkeypatch):
    victim = _largest_file(policies / "policies")
    data = bytearray(victim.read_bytes())
    data[len(data) // 3] ^= 0x04
    victim.write_bytes(bytes(data))
    _no_orbax(monkeypatch)
    with pytest.raises(CheckpointError, match="sha256 differs"):
        load_policy(policies, "baseline", 0)


@pytest.mark.parametrize(
    "content, match",
    [
        (b"{ not json", "policies.json: not valid JSON"),
        (b"", "policies.json: empty"),
        (b"\x80\x81", "policies.json: not UTF-8"),
        (b"[]", "policies.json: holds a JSON list"),
    ],
)
def test_corrupt_policies_json(policies, content, match):
    (policies / "policies.json").write_bytes(content)
    with pytest.raises(CheckpointError, match=match):
        load_policy(policies, "baseline", 0)
    with pytest.raises(CheckpointError, match=match):
        read_policies_index(policies)


def test_edited_policies_json_is_refused(policies):
    index_file = policies / "policies.json"
    obj = json.loads(index_file.read_text())
    obj["arms"] = ["other", "baseline"]  # swapped: would silently load the wrong policy
    index_file.write_text(json.dumps(obj))
    with pytest.raises(CheckpointError, match="policies.json: content differs"):
        load_policy(policies, "baseline", 0)


# --------------------------------------------------------------------------------------
# Atomic writes: modes and stale temps
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_writes_follow_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        assert files.current_umask() == umask
        atomic_write_text(tmp_path / "a.txt", "x")
        atomic_write_json(tmp_path / "b.json", {"a": 1})
        atomic_savez(tmp_path / "c.npz", x=np.zeros(2))
    finally:
        os.umask(old)
    for name in ("a.txt", "b.json", "c.npz"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, name


def test_checkpoint_pointer_and_manifest_modes_match_open(ck):
    # the fixture ran under the test process's umask; compare with what open() would give
    probe = ck.directory / "probe"
    probe.write_text("")
    want = stat.S_IMODE(probe.stat().st_mode)
    for p in [ck.directory / "latest.json", ck.directory / "step_000002" / checkpoint.CHECKSUMS]:
        assert stat.S_IMODE(p.stat().st_mode) == want


def test_remove_stale_temps(tmp_path):
    stale = [tmp_path / ".table.csv.ab_cd12z.tmp", tmp_path / "checkpoint" / ".latest.json.x1y2z3w4.tmp"]
    dirs = [tmp_path / "policies.tmp", tmp_path / "checkpoint" / "step_000003.orbax-checkpoint-tmp-17"]
    keep = [
        tmp_path / "table.csv",
        tmp_path / ".hidden",
        tmp_path / "notes.tmp",
        tmp_path / ".table.csv.short.tmp",
        tmp_path / "checkpoint" / "latest.json",
    ]
    for p in stale + keep:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("")
    for d in dirs:
        (d / "sub").mkdir(parents=True)
        (d / "sub" / "f").write_text("x")
    removed = files.remove_stale_temps(tmp_path, temp_dirs=(policy_files.STAGING_DIR,))
    assert removed == sorted(stale + dirs)
    assert all(p.exists() for p in keep) and not any(p.exists() for p in stale + dirs)
    assert (
        files.remove_stale_temps(tmp_path, temp_dirs=(policy_files.STAGING_DIR,)) == []
        and files.remove_stale_temps(tmp_path / "nope", temp_dirs=(policy_files.STAGING_DIR,)) == []
    )


def test_sigkill_during_an_atomic_write_leaves_a_temp_that_is_removed(tmp_path):
    """Kill a real writer between the write and the rename; the temp is found and removed."""
    code = (
        "import os, signal, sys\n"
        "from aero_jax.store import files\n"
        "os.replace = lambda *a: os.kill(os.getpid(), signal.SIGKILL)\n"
        "files.atomic_write_text(sys.argv[1], 'half a table')\n"
    )
    target = tmp_path / "table.csv"
    proc = subprocess.run(
        [sys.executable, "-c", code, str(target)],
        cwd=REPO,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"},
    )
    assert proc.returncode == -9
    left = list(tmp_path.glob(".table.csv.*.tmp"))
    assert len(left) == 1 and not target.exists()
    assert files.remove_stale_temps(tmp_path, temp_dirs=(policy_files.STAGING_DIR,)) == left and not left[0].exists()


@pytest.mark.parametrize(
    "error, code",
    [
        (ValueError("RESOURCE_EXHAUSTED: Error writing local file: No space left on device [OS error: 28]"), 28),
        (RuntimeError("Event loop is closed"), 5),
    ],
)
def test_a_failed_orbax_save_is_an_os_error_in_one_line(tmp_path, monkeypatch, error, code):
    class Failing:
        def save(self, *args, **kwargs):
            raise error

        def wait_until_finished(self):
            pass

    monkeypatch.setattr(checkpoint, "orbax_checkpointer", Failing)
    with pytest.raises(OSError) as err:
        Checkpointer(tmp_path / "ck").save(1, _tree(1), {"chunk": 1})
    assert err.value.errno == code and "orbax could not save" in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "ck" / "latest.json").exists()
    with pytest.raises(OSError):
        save_policies(
            tmp_path / "pol", {"log_std": np.zeros((1, 2), np.float32)}, ["a"], {"a": {"preset": "baseline"}}, 2, (8,)
        )
