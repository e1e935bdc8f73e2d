"""aero_jax.analysis.budget: the pick per voltage budget, checked against tables made by hand."""

import csv
from pathlib import Path

import numpy as np
import pytest

from aero_jax.analysis import budget

COLUMNS = [
    "arm", "reference", "seeds", "steps_to_4_mean", "steps_to_4_std", "success_rate", "deviation_mean",
    "deviation_std", "voltage_mean", "voltage_std", "deviation_ci_low", "deviation_ci_high", "voltage_ci_low",
    "voltage_ci_high", "p_deviation", "p_deviation_test", "p_voltage", "p_voltage_test", "p_success",
    "generalization_mean", "generalization_std",
]  # fmt: skip


def _table(path, rows):
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in COLUMNS})
    return path


def _arm(arm, dev, volt, rate=1.0, ref="new_setting", volt_hi=None, **kw):
    return {
        "arm": arm, "reference": ref, "seeds": 10, "success_rate": rate, "deviation_mean": dev,
        "deviation_std": 0.1, "voltage_mean": volt, "voltage_std": 0.2, "deviation_ci_low": dev - 0.1,
        "deviation_ci_high": dev + 0.1, "voltage_ci_low": volt - 0.2,
        "voltage_ci_high": volt + 0.2 if volt_hi is None else volt_hi, "steps_to_4_mean": 50000, **kw,
    }  # fmt: skip


ROWS = [
    _arm("new_setting", 3.8, 13.7, ref=""),
    _arm("new_setting+action_penalty", 3.0, 5.0),
    _arm("new_setting+action_penalty.trial_0007", 2.5, 4.5, p_deviation=0.0004, p_deviation_test="Welch"),
    _arm("new_setting+action_penalty.trial_0042", 2.9, 3.1, volt_hi=3.5),
    _arm("new_setting+action_penalty.trial_0050", 2.0, 8.0, rate=0.7),
]


def test_pick_is_the_lowest_deviation_within_each_budget(tmp_path):
    table = budget.read_table(_table(tmp_path / "table.csv", ROWS))
    # Worked by hand: within 3 V nothing (the lowest mean voltage is 3.1); within 4 V only trial 42;
    # within 5 V trial 7 (2.5 < 2.9 < 3.0); within 10 V trial 50 (2.0); at 24 V still trial 50.
    assert budget.pick(table, 3.0) is None
    assert budget.pick(table, 4.0)["arm"].endswith("trial_0042")
    assert budget.pick(table, 5.0)["arm"].endswith("trial_0007")
    assert budget.pick(table, 10.0)["arm"].endswith("trial_0050")
    assert budget.pick(table, 4.5)["arm"].endswith("trial_0007")  # a budget equal to the mean keeps it


def test_a_pick_by_the_random_profiles(tmp_path, capsys):
    """--metric generalization: within 5 V trial 7 fits the fixed profile best (2.5) but holds the
    random targets worst (4.0); trial 42 (2.9, 3.0) is the pick then. An arm without the column is
    no candidate (the penalized New setting here)."""
    rows = [dict(r) for r in ROWS]
    for r, g in zip(rows, (3.5, None, 4.0, 3.0, 2.0)):
        r.update(generalization_mean=g if g is not None else "", generalization_std=0.1 if g is not None else "")
    table = budget.read_table(_table(tmp_path / "table.csv", rows))
    assert budget.pick(table, 5.0)["arm"].endswith("trial_0007")
    assert budget.pick(table, 5.0, "generalization")["arm"].endswith("trial_0042")
    assert budget.pick(table, 10.0, "generalization")["arm"].endswith("trial_0050")
    out = tmp_path / "b.md"
    assert (
        budget.main([str(tmp_path / "table.csv"), "--budgets", "5", "--metric", "generalization", "--out", str(out)])
        == 0
    )
    text = out.read_text()
    assert "lowest mean deviation on the random profiles" in text
    assert "| 5 | new_setting+action_penalty.trial_0042 | 2.90 [2.80, 3.00] | 3.10 [2.90, 3.50] | 3.00 ± 0.10 |" in text
    assert budget.main([str(tmp_path / "table.csv"), "--metric", "auc"]) == 2
    assert "--metric 'auc': expected one of deviation, generalization" in capsys.readouterr().err
    assert budget.main([str(_table(tmp_path / "plain.csv", ROWS)), "--metric", "generalization"]) == 2
    assert "no generalization_mean column" in capsys.readouterr().err


def test_ties_go_to_the_lower_voltage(tmp_path):
    rows = [_arm("a", 2.0, 4.0), _arm("b", 2.0, 3.0), _arm("c", 2.0, 3.0)]
    table = budget.read_table(_table(tmp_path / "t.csv", rows))
    assert budget.pick(table, 10.0)["arm"] == "b"


def test_markdown_names_n_the_tests_and_the_screening(tmp_path, capsys):
    table = _table(tmp_path / "table.csv", ROWS)
    front = tmp_path / "pareto.csv"
    front.write_text(
        "number,state,final_deviation,voltage,steps_to_4\n7,COMPLETE,2.4,4.4,40000\n99,COMPLETE,2.2,3.9,never\n"
        "5,COMPLETE,1.0,30.0,\n"
    )
    out = tmp_path / "budget.md"
    assert budget.main([str(table), "--front", str(front), "--budgets", "4,3,5", "--out", str(out)]) == 0
    text = out.read_text()
    assert text == capsys.readouterr().out
    assert "n = 10 seeds\nper arm" in text
    lines = [ln for ln in text.splitlines() if ln.startswith("| ")]
    # The budgets sorted; 3 V none; 4 V trial 42, its interval (to 3.5) within 4 V: no mark.
    assert lines[1].startswith("| 3 | none within it")
    assert lines[2].startswith("| 4 | new_setting+action_penalty.trial_0042 |")
    assert lines[3].startswith("| 5 | new_setting+action_penalty.trial_0007 |")
    assert "deviation p < 0.001 (Welch)" in lines[3]
    assert "10 of 10 [72, 100 %]" in lines[3]  # Wilson 95 % for 10 of 10, worked by hand: 0.7225
    # The screening: within 4 V trial 99 (2.2, not rerun); within 5 V still 99; 3 V none.
    assert "| 4 | 99 | 2.20 | 3.90 | never | no |" in text
    assert "| 3 | none within it | | | | |" in text


def test_a_pick_whose_interval_crosses_the_budget_is_marked(tmp_path):
    table = _table(tmp_path / "table.csv", ROWS)
    out = tmp_path / "b.md"
    assert budget.main([str(table), "--budgets", "3.2", "--out", str(out)]) == 0
    assert "| 3.2 | new_setting+action_penalty.trial_0042 * |" in out.read_text()


@pytest.mark.parametrize("bad", ["", "x", "3,-1", "0", "nan"])
def test_bad_budgets_exit_2_naming_the_option(tmp_path, capsys, bad):
    table = _table(tmp_path / "table.csv", ROWS)
    out = tmp_path / "b.md"
    assert budget.main([str(table), "--budgets", bad, "--out", str(out)]) == 2
    assert "--budgets" in capsys.readouterr().err
    assert not out.exists()


def test_bad_tables_exit_2_naming_the_file_and_column(tmp_path, capsys):
    rows = [dict(ROWS[0]), dict(ROWS[1], voltage_ci_high="high")]
    table = _table(tmp_path / "table.csv", rows)
    assert budget.main([str(table)]) == 2
    err = capsys.readouterr().err
    assert "table.csv" in err and "voltage_ci_high" in err
    front = tmp_path / "pareto.csv"
    front.write_text("number,final_deviation,voltage,steps_to_4\n1,2,3,soon\n")
    assert budget.main([str(_table(tmp_path / "ok.csv", ROWS)), "--front", str(front)]) == 2
    assert "line 2: steps_to_4 = 'soon'" in capsys.readouterr().err
    front.write_text("number,voltage\n1,2\n")
    assert budget.main([str(_table(tmp_path / "ok.csv", ROWS)), "--front", str(front)]) == 2
    assert "final_deviation" in capsys.readouterr().err


TUNED = Path(__file__).resolve().parent.parent / "results" / "reference" / "tuning" / "baseline" / "best"


def test_against_reads_the_runs_the_tables_tests_are_of():
    """``--against`` tests from ``metrics.npz``'s last evaluations; against the arm the committed
    table used as the reference, it must give the table's own p values (computed by the report
    when the study was written)."""
    table = budget.read_table(TUNED / "table.csv")
    runs = budget.last_evaluations(TUNED / "metrics.npz", list(table))
    row = table["baseline"]
    assert runs["baseline"]["deviation"].mean() == pytest.approx(float(row["deviation_mean"]), abs=1e-5)
    assert runs["baseline"]["generalization"].mean() == pytest.approx(float(row["generalization_mean"]), abs=1e-5)
    assert np.nanmean(runs["baseline"]["steps"]) == pytest.approx(float(row["steps_to_4_mean"]), rel=1e-5)
    assert np.isnan(runs["baseline"]["steps"]).sum() == 10 - int(row["successes"])
    text = budget.against_tests(table, runs, "baseline", "new_setting")
    for what, col in (("steps to 4°", "p_steps"), ("deviation", "p_deviation"), ("voltage", "p_voltage")):
        assert f"{what} {budget.stats.format_p(float(row[col]))} (Welch)" in text
    assert f"reaches 4° {budget.stats.format_p(float(row['p_success']))} (Fisher)" in text
    assert budget.against_tests(table, runs, "baseline", "baseline") == "(itself)"


def test_the_markdown_tests_every_arm_against_the_named_one(tmp_path):
    out = tmp_path / "b.md"
    assert budget.main([str(TUNED / "table.csv"), "--against", "new_setting", "--budgets", "5", "--out", str(out)]) == 0
    text = out.read_text()
    every = text.split("Every arm against new_setting")[1]
    assert every.count("\n| ") == 1 + 5  # the header and the rerun's 5 arms
    assert "| new_setting | 3.84 | 13.68 | (itself) |" in every


def test_against_an_arm_that_is_not_there_exits_2(tmp_path, capsys):
    table = _table(tmp_path / "table.csv", ROWS)
    assert budget.main([str(table), "--against", "nope"]) == 2
    assert "--against 'nope': not an arm" in capsys.readouterr().err
    assert budget.main([str(table), "--against", "new_setting"]) == 2  # no metrics.npz beside it
    assert "metrics.npz" in capsys.readouterr().err


def test_two_reruns_read_together_the_first_tables_references_kept(tmp_path):
    first = _table(tmp_path / "best.csv", ROWS)
    later = [
        _arm("new_setting", 9.9, 9.9, ref=""),  # the same arm in the second program: the first's row stands
        _arm("new_setting+action_penalty", 9.0, 2.0),
        _arm("new_setting+action_penalty.trial_0015", 2.4, 4.9),
    ]
    second = tmp_path / "rerun" / "table.csv"
    second.parent.mkdir()
    _table(second, later)
    merged = budget.merge([budget.read_table(first), budget.read_table(second)])
    assert merged["new_setting"]["deviation_mean"] == "3.8" and merged["new_setting"]["_source"] == 0
    assert merged["new_setting+action_penalty.trial_0015"]["_source"] == 1
    # Within 5 V: trial 15 (2.4) now beats trial 7 (2.5); within 2 V the second table's copy of the
    # penalized arm (2.0 V) is not a candidate: its first-table row (5.0 V) stands.
    assert budget.pick(merged, 5.0)["arm"].endswith("trial_0015")
    assert budget.pick(merged, 2.5) is None
    out = tmp_path / "b.md"
    assert budget.main([str(first), str(second), "--budgets", "5", "--out", str(out)]) == 0
    assert "| 5 | new_setting+action_penalty.trial_0015 * |" in out.read_text()  # its interval reaches 5.1 V


def test_an_out_that_cannot_be_written_exits_2_naming_it(tmp_path, capsys):
    table = _table(tmp_path / "table.csv", ROWS)
    (tmp_path / "a_file").write_text("")
    where = tmp_path / "a_file" / "b.md"  # its folder is a file: the atomic write fails
    assert budget.main([str(table), "--out", str(where)]) == 2
    err = capsys.readouterr()
    assert f"--out {where}" in err.err and not err.out and not where.exists()
