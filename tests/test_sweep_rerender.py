"""``python -m aero_jax.analysis.rerender``: a finished sweep's tables from its metrics.npz and
manifest.json. A run's tables (from its in-memory result) and the rerendered ones (from the
files) must agree byte for byte; hand-made metrics give hand-computed cells; stale or missing
tables are named by --check and rewritten; bad directories are one-line errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from aero_jax.analysis import rerender
from aero_jax.config import ConfigError

TABLES = ("table.csv", "table.md", "table.tex")
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def finished(tiny_sweep_run):
    """conftest's tiny sweep with a row that is not an arm (LQI, 2.42 deg at 4.15 V), trained once
    per session (test_sweep_faults compares with the same run): its directory and its tables."""
    return tiny_sweep_run.out, tiny_sweep_run.tables


def test_the_files_give_the_tables_the_run_wrote(finished, capsys):
    out, written = finished
    assert rerender.main(["--check", str(out)]) == 0
    assert "tables current" in capsys.readouterr().out
    assert b"LQI (model-based)" in written["table.md"]  # the reference row comes back from the manifest
    assert json.loads((out / "manifest.json").read_text())["reference_rows"][0]["deviation_mean"] == 2.42


def test_stale_and_missing_tables_are_named_then_rewritten(finished, tmp_path, capsys):
    out, written = finished
    (out / "table.md").unlink()
    (out / "table.csv").write_text("arm\nedited\n")
    assert rerender.main(["--check", str(out)]) == 1
    said = capsys.readouterr().out
    assert "table.csv, table.md would change" in said, said
    assert not (out / "table.md").exists()  # --check writes nothing
    assert rerender.main([str(out)]) == 0
    assert {name: (out / name).read_bytes() for name in TABLES} == written


def test_a_manifest_without_reference_rows_is_refused_until_upgraded(finished):
    from aero_jax.analysis import upgrade

    out, written = finished
    raw = (out / "manifest.json").read_bytes()  # the session's run: put back as it was
    manifest = json.loads(raw)
    old = {k: v for k, v in manifest.items() if k != "reference_rows"}  # as manifests before it recorded them
    (out / "manifest.json").write_text(json.dumps(old))
    try:
        with pytest.raises(ConfigError, match="python -m aero_jax.analysis.upgrade"):
            rerender.rerender(out)
        assert upgrade.upgrade(out) == ["manifest.json"]  # the rows come back from table.csv
        (out / "table.md").write_text("stale")
        assert rerender.rerender(out) == ["table.md"]
        assert {name: (out / name).read_bytes() for name in TABLES} == written
    finally:
        (out / "manifest.json").write_bytes(raw)


def _hand_made(tmp_path: Path, deviation, steps=(2048, 4096)) -> Path:
    """Two arms x 2 seeds x 2 evaluations; voltages 1..8 V, random profiles 1 deg."""
    out = tmp_path / "hand"
    out.mkdir()
    np.savez(
        out / "metrics.npz",
        arms=np.array(["a", "b"]),
        seeds=np.arange(2),
        eval_steps=np.array(steps),
        deviation=np.array(deviation, np.float32),
        voltage=np.arange(1, 9, dtype=np.float32).reshape(2, 2, 2),
        generalization=np.ones((2, 2, 3), np.float32),
    )
    arms = {"a": {"label": "A", "reference": None}, "b": {"label": "B", "reference": "a"}}
    (out / "manifest.json").write_text(json.dumps({"arms": arms, "reference_rows": []}))
    return out


def test_hand_made_metrics_give_hand_computed_cells(tmp_path):
    # a: seed 0 reaches 4 deg at 4096 (9 -> 3 deg), seed 1 never (9 -> 5): one success, so no steps z.
    # b: both reach it at 2048. Last deviations a [3, 5] (mean 4, std 1), b [1, 2] (1.5, 0.5):
    # z = (1.5 - 4) / sqrt(0.5^2 + 1^2) = -2.23607. Last voltages a [2, 4], b [6, 8]: z = 4 / sqrt(2).
    out = _hand_made(tmp_path, [[[9, 3], [9, 5]], [[2, 1], [3, 2]]])
    rerender.rerender(out)
    lines = (out / "table.csv").read_text().splitlines()
    header = lines[0].split(",")
    a, b = (dict(zip(header, line.split(","))) for line in lines[1:])
    assert (a["steps_to_4_mean"], a["steps_to_4_std"], a["success_rate"]) == ("4096", "0", "0.5")
    assert (b["steps_to_4_mean"], b["steps_to_4_std"], b["success_rate"]) == ("2048", "0", "1")
    assert b["z_steps"] == ""  # one run at 4096 against two at 2048: both spreads 0, no z
    assert math.isclose(float(b["z_deviation"]), (1.5 - 4) / math.sqrt(1.25), rel_tol=1e-5)
    assert math.isclose(float(b["z_voltage"]), 4 / math.sqrt(2), rel_tol=1e-5)
    assert (b["deviation_mean"], b["deviation_std"], b["generalization_mean"]) == ("1.5", "0.5", "1")
    assert "| B | 2048 ± 0 (2/2) | n/a ∼ | 1.50 ± 0.50 | -2.24 ↑ |" in (out / "table.md").read_text()


@pytest.mark.parametrize(
    "damage, needle",
    [
        (lambda out: (out / "manifest.json").unlink(), "manifest.json: missing"),
        (lambda out: (out / "manifest.json").write_text("{"), "manifest.json: unreadable"),
        (lambda out: (out / "metrics.npz").write_bytes(b"PK\x03\x04 not a zip"), "metrics.npz: unreadable"),
        (lambda out: (out / "manifest.json").write_text(json.dumps({"arms": {"a": {}}})), "are not metrics.npz's"),
        (lambda out: (out / "manifest.json").write_text(json.dumps({"arms": {"a": {}, "b": {}}})), "without its label"),
    ],
)
def test_a_directory_that_is_not_a_finished_sweep_is_one_line_and_the_others_are_done(tmp_path, capsys, damage, needle):
    bad = _hand_made(tmp_path, np.full((2, 2, 2), 5.0))
    good = tmp_path / "good"
    bad.rename(good)
    bad = _hand_made(tmp_path, np.full((2, 2, 2), 5.0))
    damage(bad)
    assert rerender.main([str(bad), str(good)]) == 2
    captured = capsys.readouterr()
    errors = captured.err.strip().splitlines()
    assert len(errors) == 1 and errors[0].startswith("error: ") and needle in errors[0], errors
    assert (good / "table.csv").is_file() and f"{good}: table.csv, table.md, table.tex rewritten" in captured.out
    assert not (bad / "table.csv").exists()


def test_the_committed_studies_tables_are_what_this_code_writes():
    # After a change to the report, rerun `python -m aero_jax.analysis.rerender` on these.
    dirs = sorted(p.parent for p in (REPO / "results").rglob("metrics.npz") if (p.parent / "manifest.json").is_file())
    if not dirs:
        pytest.skip("no committed results in this tree (an installed wheel)")
    assert rerender.main(["--check", *map(str, dirs)]) == 0


def test_damaged_or_edited_inputs_are_one_line_each(tmp_path, capsys):
    out = _hand_made(tmp_path, np.ones((2, 2, 2)))
    manifest = json.loads((out / "manifest.json").read_text())
    cases = []
    for edit in (
        {"reference_rows": [{"arm": "LQI", "deviation_mean": "abc"}]},
        {"reference_rows": [{"arm": "LQI", "voltage_mean": float("nan")}]},
        {"reference_rows": [{"arm": "LQI", "colour": 1}]},
    ):
        (out / "manifest.json").write_text(json.dumps({**manifest, **edit}))
        cases.append(rerender.main([str(out)]))
    (out / "manifest.json").write_text(json.dumps(manifest))
    z = dict(np.load(out / "metrics.npz"))
    np.savez(out / "metrics.npz", **{**z, "seeds": np.array(2)})  # 0-d
    cases.append(rerender.main([str(out)]))
    assert cases == [2, 2, 2, 2]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(line.startswith("error:") for line in err), err


def test_a_read_only_directory_is_one_line(tmp_path, capsys):
    import os

    out = _hand_made(tmp_path, np.ones((2, 2, 2)))
    os.chmod(out, 0o500)
    try:
        if os.access(out, os.W_OK):
            pytest.skip("root writes into read-only directories")
        assert rerender.main([str(out)]) == 2
        assert "error:" in capsys.readouterr().err
    finally:
        os.chmod(out, 0o700)
