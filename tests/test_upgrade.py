"""Outputs of an older aero_jax (no checksums, manifests without reference rows or layout) are
refused with one line naming the upgrade command, and the command brings them to today's format
without changing a number."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from aero_jax.analysis import rerender, upgrade
from aero_jax.config import ConfigError
from aero_jax.learner import policy_files
from aero_jax.store.checkpointer import CHECKSUMS, Checkpointer, CheckpointError
from aero_jax.store.files import atomic_write_json

REPO = Path(__file__).resolve().parent.parent
COMMAND = "python -m aero_jax.analysis.upgrade"


def _old_policies(tmp_path) -> dict:
    """A sweep's policies as an older aero_jax wrote them: no checksum manifest, no index hashes."""
    params = {
        "actor": {"Dense_0": {"kernel": np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)}},
        "log_std": np.arange(2 * 3, dtype=np.float32).reshape(2, 3),
    }
    policy_files.save_policies(
        tmp_path,
        params,
        ["baseline", "new_setting"],
        {"baseline": {"preset": "baseline"}, "new_setting": {"preset": "new_setting"}},
        3,
        (4,),
    )
    (tmp_path / policy_files.POLICIES_DIR / CHECKSUMS).unlink()
    index = json.loads((tmp_path / policy_files.POLICIES_INDEX).read_text())
    for key in ("index_sha256", "checksums_sha256"):
        index.pop(key)
    atomic_write_json(tmp_path / policy_files.POLICIES_INDEX, index)
    return params


def test_old_policies_are_refused_naming_the_command_then_upgraded_unchanged(tmp_path):
    params = _old_policies(tmp_path)
    with pytest.raises(CheckpointError, match=COMMAND) as err:
        policy_files.load_policy(tmp_path, "new_setting", 2)
    assert "\n" not in str(err.value) and "policies.json" in str(err.value)
    assert upgrade.main(["--check", str(tmp_path)]) == 1
    assert not (tmp_path / policy_files.POLICIES_DIR / CHECKSUMS).exists()  # --check wrote nothing
    assert upgrade.main([str(tmp_path)]) == 0
    loaded = policy_files.load_policy(tmp_path, "new_setting", 2)
    np.testing.assert_array_equal(loaded.params["log_std"], params["log_std"][1, 2])
    np.testing.assert_array_equal(
        loaded.params["actor"]["Dense_0"]["kernel"], params["actor"]["Dense_0"]["kernel"][1, 2]
    )
    assert upgrade.main(["--check", str(tmp_path)]) == 0


def test_an_upgraded_policy_file_is_verified_like_a_new_one(tmp_path):
    _old_policies(tmp_path)
    upgrade.upgrade(tmp_path)
    data = next(
        p
        for p in (tmp_path / policy_files.POLICIES_DIR).rglob("*")
        if p.is_file() and p.name != CHECKSUMS and p.stat().st_size > 16
    )
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    data.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="sha256|bytes"):
        policy_files.load_policy(tmp_path, "baseline", 0)


def test_an_old_checkpoint_is_refused_then_upgraded_unchanged(tmp_path):
    tree = {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "n": np.int32(7)}
    ck = Checkpointer(tmp_path / "checkpoints")
    ck.save(5, tree, {"iteration": 1})
    (tmp_path / "checkpoints" / "step_000005" / CHECKSUMS).unlink()
    atomic_write_json(tmp_path / "checkpoints" / "latest.json", {"iteration": 1, "step": 5, "path": "step_000005"})
    with pytest.raises(CheckpointError, match=COMMAND):
        ck.restore(tree)
    assert upgrade.upgrade(tmp_path) == ["checkpoints/"]
    restored, meta = ck.restore(tree)
    np.testing.assert_array_equal(restored["w"], tree["w"])
    assert int(restored["n"]) == 7 and meta["iteration"] == 1 and meta["step"] == 5


def test_a_manifest_without_reference_rows_is_refused_then_given_the_tables_rows(tmp_path):
    out = REPO / "results" / "reference" / "ablations"
    for name in ("metrics.npz", "table.csv", "table.md", "table.tex"):
        (tmp_path / name).write_bytes((out / name).read_bytes())
    manifest = json.loads((out / "manifest.json").read_text())
    rows = manifest.pop("reference_rows")
    manifest.pop("layout"), manifest.pop("chunk_wall_s"), manifest.pop("upgraded", None)
    atomic_write_json(tmp_path / "manifest.json", manifest)
    with pytest.raises(ConfigError, match=COMMAND):
        rerender.arm_stats_from_files(tmp_path)
    assert upgrade.upgrade(tmp_path) == ["manifest.json"]
    new = json.loads((tmp_path / "manifest.json").read_text())
    assert new["reference_rows"] == rows and [r["arm"] for r in rows] == [
        "LQI (model-based)",
        "new_setting+action_penalty (hardware twin)",
    ]
    assert new["layout"] == {"devices": 6, "runs_at_once": None} and new["chunk_wall_s"] is None
    assert sorted(new["upgraded"]["added"]) == ["chunk_wall_s", "layout", "reference_rows"]
    assert rerender.rerender(tmp_path, check=True) == []  # the tables read back as they were


def test_what_is_not_an_aero_jax_output_is_refused_and_another_manifest_left_alone(tmp_path, capsys):
    (tmp_path / "thesis").mkdir()
    (tmp_path / "thesis" / "thesis.tex").write_text("x")
    cross = tmp_path / "cross"
    cross.mkdir()
    atomic_write_json(cross / "manifest.json", {"arms": ["a"], "seeds": 5})  # the SB3 cross-check's kind
    assert upgrade.main([str(tmp_path / "thesis"), str(cross)]) == 2
    err = capsys.readouterr()
    assert "holds no sweep output" in err.err and "cross: current" in err.out
    assert json.loads((cross / "manifest.json").read_text()) == {"arms": ["a"], "seeds": 5}


def test_no_directory_is_one_line(capsys):
    with pytest.raises(SystemExit) as stop:
        upgrade.main([])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "required: DIR" in err and len(err.strip().splitlines()) == 1


def test_a_file_is_not_a_directory_not_missing(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert upgrade.main([str(tmp_path / "f")]) == 2
    assert "f: not a directory" in capsys.readouterr().err  # was "no such directory"


@pytest.mark.parametrize(
    "text, needle",
    [('{"x": 1}', "not a manifest of aero_jax"), ("5", "holds a JSON int"), ("[1, 2]", "holds a JSON list")],
)
def test_a_manifest_that_is_not_aero_jaxs_is_refused_not_current(tmp_path, capsys, text, needle):
    """#37 item 10: ``upgrade --check`` called a manifest ``{"x": 1}`` current (exit 0)."""
    (tmp_path / "manifest.json").write_text(text)
    assert upgrade.main(["--check", str(tmp_path)]) == 2
    err = capsys.readouterr()
    assert needle in err.err and "current" not in err.out


def test_every_committed_reference_is_in_todays_format():
    dirs = [
        d
        for d in sorted((REPO / "results" / "reference").glob("**/"))
        if any((d / f).is_file() for f in ("manifest.json", "policies.json", "checkpoints/latest.json"))
    ]
    assert len(dirs) >= 8
    assert upgrade.main(["--check", *map(str, dirs)]) == 0
