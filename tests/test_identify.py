"""Identification: known parameters recovered from synthetic logs of the twin; bad logs refused.

The logs come from the excitation experiment on the twin (:mod:`aero_jax.hardware.excite`,
FakeClock) with a known mismatch, so a broken simulation, windowing, latency model or
optimiser shows up as a wrong parameter.
"""

from __future__ import annotations

import csv
import dataclasses

import pytest

from aero_jax.hardware.excite import ExciteConfig
from aero_jax.hardware.sim import SimConfig, with_mismatch
from aero_jax.identify import FitOptions, LogError, identify
from aero_jax.identify.cli import main
from aero_jax.identify.logs import read_log
from aero_jax.identify.report import write_plant_toml
from aero_jax.task import env as env_lib

NOMINAL = env_lib.make_params("baseline").plant
TRUTH = {"thrust_scale": 0.8, "Dp": 1.5, "Dm": 1.3, "Jprop": 1.3}
TRUE_PLANT = with_mismatch(NOMINAL, TRUTH)
FAST = FitOptions(adam_steps=60, lm_steps=12)


@pytest.fixture(scope="module")
def noisy_log(tmp_path_factory, twin):
    """The twin as it is: encoder noise, 0.125 deg counts, 20 ms latency."""
    out = tmp_path_factory.mktemp("noisy")
    twin.excite(out, ExciteConfig(seconds=60.0), SimConfig(mismatch=dict(TRUTH), seed=1))
    return out


@pytest.fixture(scope="module")
def noisy_report(noisy_log):
    return identify([noisy_log], options=FAST)


def _rel_errors(report):
    return {k: report["plant"][k] / float(getattr(TRUE_PLANT, k)) - 1.0 for k in TRUTH}


def test_recovers_known_parameters_noise_free(tmp_path, twin):
    twin.excite(tmp_path, ExciteConfig(seconds=40.0), SimConfig.ideal(mismatch=dict(TRUTH)))
    log = tmp_path
    report = identify([log], options=FAST)
    err = _rel_errors(report)
    assert all(abs(e) < 0.005 for e in err.values()), err  # stated tolerance: 0.5 %
    # what remains is the smoothed initial rate of each held-out window (no fit there)
    assert report["identification"]["error_deg"]["heldout_free_run_rms"] < 0.1
    assert report["identification"]["not_identifiable"] == []


def test_recovers_known_parameters_from_noisy_quantised_delayed_log(noisy_report):
    ident = noisy_report["identification"]
    err = _rel_errors(noisy_report)
    tol = {"thrust_scale": 0.01, "Dp": 0.03, "Dm": 0.01, "Jprop": 0.05}  # stated tolerances
    assert all(abs(err[k]) < tol[k] for k in TRUTH), err
    assert ident["latency_s"] == pytest.approx(0.02) and "excite.json" in ident["latency_source"]
    for k in TRUTH:  # uncertainties are reported, finite and small for well-excited fields
        assert 0.0 < ident["relative_std"][k] < 0.05
    e = ident["error_deg"]
    assert e["heldout_free_run_rms"] < 0.3 < e["heldout_free_run_rms_nominal"]


def test_plant_file_is_read_by_make_params(noisy_report, tmp_path):
    path = tmp_path / "id.toml"
    write_plant_toml(path, noisy_report, "test")
    params = env_lib.make_params("new_setting+action_penalty", plant_file=path)
    for k, v in noisy_report["plant"].items():
        assert float(getattr(params.plant, k)) == pytest.approx(v, rel=1e-6)
    assert float(params.plant.Jp) == float(NOMINAL.Jp)  # a field not fitted stays nominal


# --- bad input -----------------------------------------------------------------------


def _write(path, rows, columns=None):
    columns = columns or list(rows[0])
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return path


def _cli_error(capsys, *argv):
    assert main(list(argv)) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    return err


def test_bad_logs_are_refused_naming_the_file(noisy_log, tmp_path, capsys, twin):
    rows = twin.rows(noisy_log / "transitions.csv")
    out = str(tmp_path / "x.toml")
    missing = _write(tmp_path / "missing.csv", rows, [c for c in rows[0] if c != "voltage_v"])
    assert "missing column(s) voltage_v" in _cli_error(capsys, str(missing), "--out", out)
    bad = [dict(r) for r in rows]
    bad[100]["pitch_rad"] = "nan"
    nan = _write(tmp_path / "nan.csv", bad)
    err = _cli_error(capsys, str(nan), "--out", out)
    assert str(nan) in err and "row 101: pitch_rad is NaN" in err
    short = _write(tmp_path / "short.csv", rows[:30])
    assert "too short" in _cli_error(capsys, str(short), "--out", out)
    sat = [dict(r, voltage_v="24" if i % 2 else "-24") for i, r in enumerate(rows)]
    sat_path = _write(tmp_path / "saturated.csv", sat)
    err = _cli_error(capsys, str(sat_path), "--out", out)
    assert str(sat_path) in err and "saturated at +-24 V" in err
    zero = _write(tmp_path / "zero.csv", [dict(r, voltage_v="0") for r in rows])
    assert "0 V throughout" in _cli_error(capsys, str(zero), "--out", out)
    assert "no such file" in _cli_error(capsys, str(tmp_path / "nothing"), "--out", out)
    assert "no transitions.csv" in _cli_error(capsys, str(tmp_path), "--out", out)
    garbage = tmp_path / "garbage.csv"
    garbage.write_text("")
    assert "empty file" in _cli_error(capsys, str(garbage), "--out", out)
    assert not (tmp_path / "x.toml").exists()  # nothing written on bad input


def test_bad_arguments_are_refused(noisy_log, tmp_path, capsys):
    out = str(tmp_path / "x.toml")
    assert "not a field that can be fitted" in _cli_error(capsys, str(noisy_log), "--out", out, "--fit", "Dp,bogus")
    assert "named twice" in _cli_error(capsys, str(noisy_log), "--out", out, "--fit", "Dp,Dp")
    assert "must end in .toml" in _cli_error(capsys, str(noisy_log), "--out", str(tmp_path / "x.txt"))


def test_read_log_splits_at_stops_and_clock_gaps(noisy_log, twin):
    data = read_log(noisy_log / "transitions.csv")
    assert len(data.stretches) == 1  # one session: one stretch (the stop row ends it)
    rows = twin.rows(noisy_log / "transitions.csv")
    n = sum(r["phase"] != "stop" for r in rows)
    assert sum(len(s.pitch) for s in data.stretches) == n
    with pytest.raises(LogError, match="too short"):
        read_log(noisy_log / "transitions.csv", min_periods=10**6)


# --- identifiability (slow: two more compiles) ---------------------------------------


@pytest.mark.slow
def test_a_null_direction_is_reported_not_identifiable(noisy_log):
    # Jp scales every torque's effect: (Jp, thrust, Dp, Dm) all x c give the same pitch.
    report = identify([noisy_log], fields=("thrust_scale", "Dp", "Dm", "Jprop", "Jp"), options=FAST)
    ident = report["identification"]
    assert ident["not_identifiable"] == ["Jp"] and "Jp" not in report["plant"]
    assert any("Jp" in d and "thrust_scale" in d for d in ident["weak_directions"])
    err = _rel_errors(report)
    assert all(abs(err[k]) < 0.05 for k in TRUTH), err


@pytest.mark.slow
def test_dead_zone_and_latency_recovered_when_asked(tmp_path, twin):
    plant = NOMINAL.replace(dead_zone=0.6)
    cfg = SimConfig(mismatch={"thrust_scale": 0.8}, latency_s=0.03, seed=2)
    twin.excite(
        tmp_path, ExciteConfig(seconds=60.0), cfg, plant=plant, model=NOMINAL, info={"name": "quanser"}
    )  # no latency recorded
    report = identify(
        [tmp_path], fields=("thrust_scale", "dead_zone"), options=dataclasses.replace(FAST, adam_steps=150)
    )
    ident = report["identification"]
    assert ident["latency_source"].startswith("fitted")
    assert report["plant"]["dead_zone"] == pytest.approx(0.6, abs=0.06)
    assert report["plant"]["thrust_scale"] == pytest.approx(0.8, rel=0.02)
    assert ident["latency_s"] == pytest.approx(0.03, abs=0.006)
