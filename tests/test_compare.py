"""``python -m aero_jax.analysis.compare``: z per arm and metric between two runs, hand-worked."""

import math

import pytest

from aero_jax.config import ConfigError
from aero_jax.analysis import compare

HEADER = ("arm,reference,seeds,steps_to_4_mean,steps_to_4_std,success_rate,deviation_mean,deviation_std,"
          "voltage_mean,voltage_std,z_steps,z_deviation,z_voltage,generalization_mean,generalization_std\n")


def table(path, rows):
    path.write_text(HEADER + "".join(rows))
    return path


@pytest.fixture
def tables(tmp_path):
    ref = table(tmp_path / "ref.csv", [
        "a,,10,30000,4000,1,3.0,0.3,4.0,0.4,,,,2.5,0.5\n",
        "b,a,10,900000,0,0.1,6.0,2.0,3.0,0.5,,,,5.0,1.0\n",
        "lqi,,,,,,2.1,,,,,,,,\n",  # a reference row (no success rate) is not an arm
    ])
    cand = table(tmp_path / "cand.csv", [
        "b,a,10,800000,100000,0.3,5.0,2.0,3.5,0.5,,,,4.0,1.0\n",
        "a,,10,33000,3000,1,3.3,0.4,4.1,0.3,,,,2.5,0.5\n",
        "c,,10,1,1,1,1,1,1,1,,,,1,1\n",  # only in the candidate: left out
    ])
    return ref, cand


def test_z_per_metric_by_hand(tables):
    rows = compare.compare(compare.read_table(tables[0]), compare.read_table(tables[1]))
    assert [r["arm"] for r in rows] == ["a", "b"]  # the reference's order, common arms only
    a, b = rows
    assert a["steps"][4] == pytest.approx(3000 / 5000)  # (33000 - 30000) / sqrt(3000^2 + 4000^2)
    assert a["deviation"][4] == pytest.approx(0.3 / 0.5)  # sqrt(0.4^2 + 0.3^2) = 0.5
    assert a["voltage"][4] == pytest.approx(0.1 / 0.5)
    assert a["generalization"][4] == pytest.approx(0.0)
    assert math.isnan(b["steps"][4])  # one successful reference run: no spread, n/a
    assert b["deviation"][4] == pytest.approx(-1.0 / math.sqrt(8))
    assert b["success"] == (0.1, 0.3) and b["seeds"] == (10, 10)


def test_verdict_and_exit_status(tables, tmp_path, capsys):
    out = tmp_path / "cmp.md"
    assert compare.main([str(tables[0]), str(tables[1]), "--labels", "f32,bf16", "--out", str(out)]) == 0
    text = out.read_text()
    assert "steps to 4° (f32)" in text and "n/a" in text
    assert "All |z| < 1 (largest 0.71, b: voltage)" in text  # (3.5 - 3.0) / sqrt(0.5) = 0.707
    assert text == capsys.readouterr().out
    assert compare.main([str(tables[0]), str(tables[1]), "--max-z", "0.65"]) == 1
    assert "**+0.71**" in capsys.readouterr().out


@pytest.mark.parametrize("args, needle", [
    (["missing.csv", "{cand}"], "missing.csv: cannot read"),
    (["{bad}", "{cand}"], "not a sweep table.csv"),
    (["{ref}", "{cand}", "--labels", "one"], "expected two labels"),
    (["{ref}", "{cand}", "--max-z", "0"], "positive number"),
    (["{ref}", "{other}"], "no arm in common"),
])
def test_bad_input_is_one_line_and_exit_2(tables, tmp_path, capsys, args, needle):
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y\n1,2\n")
    other = table(tmp_path / "other.csv", ["z,,10,1,1,1,1,1,1,1,,,,1,1\n"])
    paths = {"ref": tables[0], "cand": tables[1], "bad": bad, "other": other}
    argv = [a.format(**paths) if "{" in a else a for a in args]
    if argv[0] == "missing.csv":
        argv[0] = str(tmp_path / "missing.csv")
    assert compare.main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1


def test_read_table_names_the_file(tmp_path):
    with pytest.raises(ConfigError, match="nope.csv"):
        compare.read_table(tmp_path / "nope.csv")


# ---- bad input: one line, exit 2 (each passed or tracebacked before) ---------------------


def _table_text(**cells) -> str:
    row = {"arm": "a", "seeds": "10", "success_rate": "1.0", "steps_to_4_mean": "20000", "steps_to_4_std": "1000",
           "deviation_mean": "3.0", "deviation_std": "0.2", "voltage_mean": "4.0", "voltage_std": "0.3", **cells}
    return ",".join(row) + "\n" + ",".join(row.values()) + "\n"


@pytest.mark.parametrize("cells, needle", [
    ({"deviation_mean": "nan"}, "not a finite number"),
    ({"deviation_std": "inf"}, "not a finite number"),
    ({"voltage_mean": "abc"}, "not a number"),
    ({"deviation_mean": ""}, "not a number"),
])
def test_a_bad_candidate_cell_is_refused_naming_line_and_column(tmp_path, capsys, cells, needle):
    ref, cand = tmp_path / "ref.csv", tmp_path / "cand.csv"
    ref.write_text(_table_text())
    cand.write_text(_table_text(**cells))
    assert compare.main([str(ref), str(cand)]) == 2
    err = capsys.readouterr().err
    assert needle in err and "line 2" in err and str(cand) in err and len(err.strip().splitlines()) == 1


def test_duplicate_arms_non_utf8_and_an_unwritable_out_are_refused(tmp_path, capsys):
    ref, dup, raw = tmp_path / "ref.csv", tmp_path / "dup.csv", tmp_path / "raw.csv"
    ref.write_text(_table_text())
    dup.write_text(_table_text() + _table_text().splitlines()[1] + "\n")
    raw.write_bytes(b"arm,seeds\n\xff\xfe,1\n")
    assert compare.main([str(ref), str(dup)]) == 2 and "appears twice" in capsys.readouterr().err
    assert compare.main([str(ref), str(raw)]) == 2 and "not UTF-8" in capsys.readouterr().err
    assert compare.main([str(ref), str(ref), "--out", str(tmp_path)]) == 2  # a directory
    assert "--out" in capsys.readouterr().err
