"""python -m aero_jax.tools.twin_units: a study's policies on the twin as other units.

The twin without noise, quantisation or latency integrates the JAX model's plant, so its
deviation must equal the eval's own JAX-model deviation (an independent program); the evals
run in worker processes must equal ``python -m aero_jax.hardware eval`` run as its own program."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats as sps

from aero_jax.tools import twin_units

EXACT = "exact=--sensor-noise-deg 0 --no-quantize --latency-s 0"


def test_noise_free_twin_equals_the_jax_model_and_the_table_is_the_evals(tmp_path, random_policy_sweep, capsys):
    out = tmp_path / "units"
    assert (
        twin_units.main(
            [
                str(random_policy_sweep),
                "--seeds",
                "1",
                "--jobs",
                "1",
                "--unit",
                EXACT,
                "--unit",
                "weak=--mismatch thrust_scale=0.5",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    runs = json.loads((out / "runs.json").read_text())
    assert runs["units"]["weak"] == "--mismatch thrust_scale=0.5"
    exact = json.loads((out / "evals" / "baseline_exact_seed0" / "eval_metrics.json").read_text())
    assert exact["deviation_deg"] == pytest.approx(exact["model"]["deviation_deg"], abs=1e-3)
    weak = runs["runs"]["baseline"]["weak"][0]
    assert weak["deviation_deg"] != pytest.approx(exact["deviation_deg"], abs=1e-3)  # the unit differs
    table = (out / "table.md").read_text()
    assert f"| baseline | exact | {exact['deviation_deg']:.2f} |" in table


def test_a_failing_eval_ends_the_command_in_one_line(tmp_path, random_policy_sweep, capsys):
    rc = twin_units.main(
        [
            str(random_policy_sweep),
            "--seeds",
            "1",
            "--jobs",
            "1",
            "--unit",
            "bad=--mismatch Jp=0",
            "--out",
            str(tmp_path / "u"),
        ]
    )
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error:") and "exit 2" in err[-1]
    assert not (tmp_path / "u" / "table.md").exists()


def test_unknown_arms_and_bad_units_are_refused(random_policy_sweep, capsys):
    assert twin_units.main([str(random_policy_sweep), "--arms", "nope"]) == 2
    assert "unknown arm(s) nope; valid arms: baseline" in capsys.readouterr().err
    assert twin_units.main([str(random_policy_sweep), "--unit", "no flags"]) == 2
    assert "expected NAME=FLAGS" in capsys.readouterr().err
    assert twin_units.main([str(random_policy_sweep), "--jobs", "0"]) == 2
    assert "--jobs 0: give 1 or more" in capsys.readouterr().err


def test_an_eval_in_process_gives_the_eval_commands_own_numbers(tmp_path, random_policy_sweep):
    """--jobs 1 (the lean in-process eval: no plot, the model run jitted) against the command's
    own main, unpatched, for the same seed: the same twin numbers, bit for bit."""
    from aero_jax.hardware import cli

    unit = "--mismatch thrust_scale=0.8 Dp=1.5"
    out = tmp_path / "lean"
    module_before = dict(vars(cli))
    assert (
        twin_units.main(
            [str(random_policy_sweep), "--seeds", "1", "--jobs", "1", "--unit", f"u={unit}", "--out", str(out)]
        )
        == 0
    )
    lean = json.loads((out / "runs.json").read_text())["runs"]["baseline"]["u"][0]
    assert dict(vars(cli)) == module_before  # the lean eval is cli.main's own options: nothing patched
    assert cli.main(twin_units.eval_argv(random_policy_sweep, "baseline", 0, unit.split(), tmp_path / "cmd")) == 0
    m = json.loads((tmp_path / "cmd" / "eval_metrics.json").read_text())
    assert (lean["deviation_deg"], lean["voltage"]) == (m["deviation_deg"], m["voltage"])
    assert (tmp_path / "cmd" / "eval_trace.png").exists()
    assert not (out / "evals" / "baseline_u_seed0" / "eval_trace.png").exists()


@pytest.mark.slow
def test_seeds_in_worker_processes_give_the_eval_commands_own_numbers(tmp_path, random_policy_sweep):
    """Two seeds in a pool of two spawned workers: each seed's metrics are those of
    ``python -m aero_jax.hardware eval`` run alone for that seed, bit for bit."""
    unit = "--mismatch thrust_scale=0.8 Dp=1.5"
    out = tmp_path / "pool"
    assert twin_units.main([str(random_policy_sweep), "--jobs", "2", "--unit", f"u={unit}", "--out", str(out)]) == 0
    runs = json.loads((out / "runs.json").read_text())["runs"]["baseline"]["u"]
    assert [r["seed"] for r in runs] == [0, 1]
    alone = tmp_path / "alone"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "aero_jax.hardware",
            "eval",
            "--backend",
            "sim",
            "--no-realtime",
            "--policy",
            str(random_policy_sweep),
            "--arm",
            "baseline",
            "--seed",
            "1",
            "--out",
            str(alone),
            "--log-level",
            "WARNING",
            *unit.split(),
        ],
        check=True,
        capture_output=True,
    )
    m = json.loads((alone / "eval_metrics.json").read_text())
    assert (runs[1]["deviation_deg"], runs[1]["voltage"]) == (m["deviation_deg"], m["voltage"])
    assert runs[0]["deviation_deg"] != runs[1]["deviation_deg"]  # the seeds are different policies


def test_the_table_s_intervals_and_test_are_scipy_s_and_wilson_s():
    """Hand-made runs: 10 seeds a side; 7 of the first arm's under 4 deg."""
    rng = np.random.default_rng(3)
    a = np.r_[rng.uniform(2.5, 3.9, 7), [4.5, 5.0, 6.0]]
    b = rng.uniform(3.0, 6.0, 10)
    rows = {
        arm: {"u": [{"seed": i, "deviation_deg": float(v), "voltage": 3.0 + i} for i, v in enumerate(x)]}
        for arm, x in (("a", a), ("b", b))
    }
    ref, other = twin_units.table(rows, ["a", "b"], ["u"])
    assert ref["seeds < 4 deg"] == 7 and ref["test"] == ""
    # Wilson 7 of 10 by hand: centre (7 + z^2/2)/(10 + z^2), half z sqrt(7*3/10 + z^2/4)/(10 + z^2)
    z = 1.959963984540054
    centre, half = (7 + z * z / 2) / (10 + z * z), z * math.sqrt(2.1 + z * z / 4) / (10 + z * z)
    assert ref["share < 4 deg Wilson 95% low"] == pytest.approx(centre - half, abs=1e-9)
    assert ref["share < 4 deg Wilson 95% high"] == pytest.approx(centre + half, abs=1e-9)
    assert (round(centre - half, 2), round(centre + half, 2)) == (0.40, 0.89)
    assert other["test"] == "Welch"
    assert other["p deviation vs a"] == pytest.approx(sps.ttest_ind(b, a, equal_var=False).pvalue, rel=1e-9)
    assert ref["mean deviation 95% low (deg)"] < a.mean() < ref["mean deviation 95% high (deg)"]
    assert ref["median deviation (deg)"] == pytest.approx(np.median(a))
    md = twin_units.markdown([ref, other])
    assert "| a | u | " in md and "7/10 [40-89 %]" in md and "(Welch, n = 10 + 10)" in md
