"""python -m aero_jax.tools.twin_units: a study's policies on the twin as other units.

The twin without noise, quantisation or latency integrates the JAX model's plant, so its
deviation must equal the eval's own JAX-model deviation (an independent program)."""

import json

import pytest

from aero_jax.tools import twin_units

EXACT = "exact=--sensor-noise-deg 0 --no-quantize --latency-s 0"


def test_noise_free_twin_equals_the_jax_model_and_the_table_is_the_evals(tmp_path, random_policy_sweep, capsys):
    out = tmp_path / "units"
    assert twin_units.main([str(random_policy_sweep), "--seeds", "1", "--unit", EXACT,
                            "--unit", "weak=--mismatch thrust_scale=0.5", "--out", str(out)]) == 0
    runs = json.loads((out / "runs.json").read_text())
    assert runs["units"]["weak"] == "--mismatch thrust_scale=0.5"
    exact = json.loads((out / "evals" / "baseline_exact_seed0" / "eval_metrics.json").read_text())
    assert exact["deviation_deg"] == pytest.approx(exact["model"]["deviation_deg"], abs=1e-3)
    weak = runs["runs"]["baseline"]["weak"][0]
    assert weak["deviation_deg"] != pytest.approx(exact["deviation_deg"], abs=1e-3)  # the unit differs
    table = (out / "table.md").read_text()
    assert f"| baseline | exact | {exact['deviation_deg']:.2f} |" in table


def test_a_failing_eval_ends_the_command_in_one_line(tmp_path, random_policy_sweep, capsys):
    rc = twin_units.main([str(random_policy_sweep), "--seeds", "1", "--unit", "bad=--mismatch Jp=0",
                          "--out", str(tmp_path / "u")])
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error:") and "exit 2" in err[-1]
    assert not (tmp_path / "u" / "table.md").exists()


def test_unknown_arms_and_bad_units_are_refused(random_policy_sweep, capsys):
    assert twin_units.main([str(random_policy_sweep), "--arms", "nope"]) == 2
    assert "unknown arm(s) nope; valid arms: baseline" in capsys.readouterr().err
    assert twin_units.main([str(random_policy_sweep), "--unit", "no flags"]) == 2
    assert "expected NAME=FLAGS" in capsys.readouterr().err
