"""``python -m aero_jax.analysis.compare``: z per arm and metric between two runs, hand-worked."""

import math

import pytest

from aero_jax.analysis import compare
from aero_jax.config import ConfigError

HEADER = (
    "arm,reference,seeds,steps_to_4_mean,steps_to_4_std,success_rate,deviation_mean,deviation_std,"
    "voltage_mean,voltage_std,z_steps,z_deviation,z_voltage,generalization_mean,generalization_std\n"
)


def table(path, rows):
    path.write_text(HEADER + "".join(rows))
    return path


@pytest.fixture
def tables(tmp_path):
    ref = table(
        tmp_path / "ref.csv",
        [
            "a,,10,30000,4000,1,3.0,0.3,4.0,0.4,,,,2.5,0.5\n",
            "b,a,10,900000,0,0.1,6.0,2.0,3.0,0.5,,,,5.0,1.0\n",
            "lqi,,,,,,2.1,,,,,,,,\n",  # a reference row (no success rate) is not an arm
        ],
    )
    cand = table(
        tmp_path / "cand.csv",
        [
            "b,a,10,800000,100000,0.3,5.0,2.0,3.5,0.5,,,,4.0,1.0\n",
            "a,,10,33000,3000,1,3.3,0.4,4.1,0.3,,,,2.5,0.5\n",
            "c,,10,1,1,1,1,1,1,1,,,,1,1\n",  # only in the candidate: left out
        ],
    )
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
    # The candidate's extra arm c fails the verdict unless only the common arms are compared.
    assert compare.main([str(tables[0]), str(tables[1]), "--labels", "f32,bf16"]) == 1
    assert "- in the candidate only: c" in capsys.readouterr().out
    assert (
        compare.main([str(tables[0]), str(tables[1]), "--labels", "f32,bf16", "--out", str(out), "--common-only"]) == 0
    )
    text = out.read_text()
    assert "steps to 4° (f32)" in text and "n/a" in text
    assert "every |z| < 1 (largest 0.71, b: voltage)" in text  # (3.5 - 3.0) / sqrt(0.5) = 0.707
    assert "the arms both tables hold compared (--common-only)" in text
    assert "1 of 10 / 3 of 10" in text  # the success counts as the counts they are
    assert text == capsys.readouterr().out
    assert compare.main([str(tables[0]), str(tables[1]), "--max-z", "0.65", "--common-only"]) == 1
    out = capsys.readouterr().out
    assert "**+0.71**" in out and "- b: voltage |z| = 0.71 >= 0.65" in out


def test_welch_from_the_tables_stats_by_hand(tables):
    # b's voltage: 3.0 +- 0.5 against 3.5 +- 0.5, population stds over 10 seeds: sample std
    # 0.5 sqrt(10/9) = 0.52705, t = 0.5 / sqrt(2 * 0.52705^2 / 10) = 2.1213, df 18 (equal
    # spreads), p = 2 t.sf(2.1213, 18) = 0.0481.
    from scipy.stats import t as student

    rows = compare.compare(compare.read_table(tables[0]), compare.read_table(tables[1]))
    b = rows[1]
    t = 0.5 / math.sqrt(2 * (0.5 * math.sqrt(10 / 9)) ** 2 / 10)
    assert t == pytest.approx(2.1213, abs=1e-4)
    assert b["voltage"][5] == pytest.approx(2 * student.sf(t, 18), rel=1e-9)
    assert b["voltage"][5] == pytest.approx(0.0481, abs=1e-4)


def test_different_runs_are_not_called_the_same(tmp_path, capsys):
    # The #37 case: one seed each (every spread 0), 8.41 against 17.60 deg: no z exists, and the
    # verdict must not pass; a success rate of 10 of 10 against 0 of 10 fails on its own
    # (Fisher p = 1.1e-5); a reference arm missing from the candidate fails too.
    one = table(tmp_path / "one.csv", ["a,,1,20000,0,1,8.41,0,3.0,0,,,,8.0,0\n"])
    other = table(tmp_path / "other.csv", ["a,,1,30000,0,1,17.60,0,5.0,0,,,,9.0,0\n"])
    assert compare.main([str(one), str(other)]) == 1
    out = capsys.readouterr().out
    assert "a: deviation 8.41 against 17.6 with no spread to compare them by (z undefined)" in out
    assert "The same within" not in out
    assert compare.main([str(one), str(one)]) == 0  # identical constants are the same
    capsys.readouterr()
    ok = table(
        tmp_path / "ok.csv",
        ["a,,10,20000,1000,1,3.0,0.3,3.0,0.3,,,,3.0,0.3\n", "b,,10,20000,1000,1,3.0,0.3,3.0,0.3,,,,3.0,0.3\n"],
    )
    fail = table(tmp_path / "fail.csv", ["a,,10,,,0,3.0,0.3,3.0,0.3,,,,3.0,0.3\n"])
    assert compare.main([str(ok), str(fail)]) == 1
    out = capsys.readouterr().out
    assert "a: reached 4° in 10 of 10 against 0 of 10 (Fisher p = 1.1e-05 < 0.05)" in out
    assert "- in the reference only: b" in out


def test_a_byte_order_mark_is_read_and_a_negative_std_refused(tmp_path, capsys):
    rows = ["a,,10,30000,4000,1,3.0,0.3,4.0,0.4,,,,2.5,0.5\n"]
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + (HEADER + rows[0]).encode())
    assert list(compare.read_table(bom)) == ["a"]
    neg = table(tmp_path / "neg.csv", ["a,,10,30000,4000,1,3.0,-0.3,4.0,0.4,,,,2.5,0.5\n"])
    assert compare.main([str(bom), str(neg)]) == 2
    err = capsys.readouterr().err
    assert "deviation_std = '-0.3': must be >= 0" in err and err.count("\n") == 1


@pytest.mark.parametrize(
    "args, needle",
    [
        (["missing.csv", "{cand}"], "missing.csv: cannot read"),
        (["{bad}", "{cand}"], "not a sweep table.csv"),
        (["{ref}", "{cand}", "--labels", "one"], "expected two labels"),
        (["{ref}", "{cand}", "--max-z", "0"], "positive number"),
        (["{ref}", "{other}"], "no arm in common"),
    ],
)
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
    row = {
        "arm": "a",
        "seeds": "10",
        "success_rate": "1.0",
        "steps_to_4_mean": "20000",
        "steps_to_4_std": "1000",
        "deviation_mean": "3.0",
        "deviation_std": "0.2",
        "voltage_mean": "4.0",
        "voltage_std": "0.3",
        **cells,
    }
    return ",".join(row) + "\n" + ",".join(row.values()) + "\n"


@pytest.mark.parametrize(
    "cells, needle",
    [
        ({"deviation_mean": "nan"}, "not a finite number"),
        ({"deviation_std": "inf"}, "not a finite number"),
        ({"voltage_mean": "abc"}, "not a number"),
        ({"deviation_mean": ""}, "not a number"),
    ],
)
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
