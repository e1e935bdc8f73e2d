"""aero_jax.analysis.startup: the start-up trials' comparisons, against values worked by hand and
scipy's tests on the same numbers."""

import csv
import json

import pytest
from scipy import stats as sps

from aero_jax.analysis import startup

HEADER = ["number", "state", "final_deviation", "voltage", "success_rate", "param_flag", "param_dial", "param_same"]


def _search(tmp_path, rows, startup_trials=8):
    out = tmp_path / "search"
    out.mkdir()
    with open(out / "trials.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(HEADER)
        w.writerows(rows)
    (out / "search.json").write_text(json.dumps({"spec": {"search": {"startup_trials": startup_trials}}}))
    return out


# Trials 0-3 have the flag on and reach 4 deg in every seed; 4-7 have it off and do not. The dial
# rises with the deviation (rank correlation 1). Trials 8-9 come after the start-up: not read.
DEV = [2.0, 2.5, 3.0, 2.2, 6.0, 5.0, 7.0, 5.5]
ROWS = [
    [i, "COMPLETE", DEV[i], 3.0 + 0.1 * i, 1.0 if i < 4 else 0.6667, i < 4, DEV[i] * 10, True] for i in range(8)
] + [[8, "COMPLETE", 1.0, 1.0, 1.0, False, 0.0, True], [9, "RUNNING", "", "", "", True, 1.0, True]]


def test_a_flag_and_a_dial_against_hand_worked_values(tmp_path):
    out = _search(tmp_path, ROWS)
    rows = [r for r in startup.read_trials(out) if int(r["number"]) < startup.startup_count(out)]
    bools, numbers = startup.compare_knobs(rows)
    (flag,) = bools  # "same" holds one value: nothing to compare
    assert (flag["true_n"], flag["true_full"], flag["false_n"], flag["false_full"]) == (4, 4, 4, 0)
    # Fisher, two-sided, 4 of 4 against 0 of 4: the two extreme tables of C(8, 4) = 70, so 2 / 70.
    assert flag["p_full"] == pytest.approx(2 / 70)
    assert flag["true_deviation"] == pytest.approx(sum(DEV[:4]) / 4)
    welch = sps.ttest_ind(DEV[:4], DEV[4:], equal_var=False).pvalue  # 4 trials a side: a permutation test
    assert flag["deviation_test"] == "permutation" and flag["p_deviation"] == pytest.approx(2 / 70, abs=0.01)
    assert welch < 0.01
    (dial,) = [r for r in numbers if r["knob"] == "dial"]
    assert dial["rho_deviation"] == pytest.approx(1.0)
    rho, p = sps.spearmanr([d * 10 for d in DEV], [3.0 + 0.1 * i for i in range(8)])
    assert (dial["rho_voltage"], dial["p_voltage"]) == (pytest.approx(rho), pytest.approx(p))


def test_the_markdown_says_n_and_reads_only_the_start_up(tmp_path, capsys):
    out = _search(tmp_path, ROWS)
    dest = tmp_path / "startup.md"
    assert startup.main([str(out), "--out", str(dest)]) == 0
    text = dest.read_text()
    assert "n = 8 trials" in text
    assert "| flag | true | 4 | 4 of 4 [51, 100 %] | 0.029 F |" in text  # Wilson 4 of 4: 4 / (4 + 1.96^2)
    # After the start-up: trial 8 (flag false, complete); trial 9 still runs and is not counted.
    assert "After the start-up the sampler chose: flag true in 0 of 1 trials; same true in 1 of 1 trials" in text


def test_bad_input_exits_2_naming_what(tmp_path, capsys):
    out = _search(tmp_path, ROWS)
    assert startup.main([str(out), "--trials", "10"]) == 2  # trial 9 still runs
    assert "9 of the first 10 trials are complete" in capsys.readouterr().err
    assert startup.main([str(out), "--trials", "2"]) == 2
    assert "--trials 2" in capsys.readouterr().err
    assert startup.main([str(tmp_path / "nowhere")]) == 2
    assert "trials.csv: cannot read" in capsys.readouterr().err
    (out / "search.json").write_text("{}")
    assert startup.main([str(out)]) == 2
    assert "give --trials N" in capsys.readouterr().err
