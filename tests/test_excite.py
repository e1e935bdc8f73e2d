"""The excitation experiment on the twin: logs, safety, restart, CLI (no JAX training)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aero_jax.hardware.backend import HardwareFault
from aero_jax.hardware.cli import main
from aero_jax.hardware.excite import ExciteConfig, finished_segments, segment_signals
from aero_jax.hardware.logs import read_events, read_transitions
from aero_jax.hardware.safety import SafetyConfig
from aero_jax.hardware.sim import Faults, SimConfig

SAFETY = SafetyConfig(max_voltage=24.0, pitch_limit=math.radians(55.0))
"""The excitation's limits (the ``twin.excite`` default): 24 V, 55 deg."""


def test_signals_stay_in_range_and_are_deterministic():
    cfg = ExciteConfig()
    for i in range(cfg.n_segments):
        ref, prbs, release = segment_signals(cfg, i, 0.0, 0.1)
        assert np.max(np.abs(np.degrees(ref))) <= 40.0 + 1e-9
        assert np.all(prbs[release] == 0.0) and set(np.unique(np.abs(prbs))) <= {0.0, cfg.prbs_v}
        again = segment_signals(cfg, i, 0.0, 0.1)
        assert all(np.array_equal(a, b) for a, b in zip((ref, prbs, release), again))


def test_excite_logs_every_period_and_stops_safely(tmp_path, twin):
    cfg = ExciteConfig(seconds=40.0)  # two segments
    summary, backend = twin.excite(tmp_path, cfg, SimConfig(mismatch={"thrust_scale": 0.8, "Dm": 1.3}))
    assert summary["complete"] and summary["aborted"] == []
    log = read_transitions(tmp_path / "transitions.csv")
    phases = log["phase"]
    assert phases.count("excite") == 2 * 200 and phases[-1] == "stop"
    pitch = np.array([float(v) for v in log["pitch_rad"]])
    volts = np.array([float(v) for v in log["voltage_v"]])
    assert np.max(np.abs(pitch)) < SAFETY.pitch_limit
    assert np.max(np.abs(volts)) > 2.0  # the excitation is in the log, as applied
    assert not backend.amp_enabled and backend.commanded == 0.0  # 0 V, amplifier off
    assert finished_segments(tmp_path / "events.jsonl") == {0, 1}
    events = [e["event"] for e in read_events(tmp_path / "events.jsonl")]
    assert events.count("segment_done") == 2 and "stopped" in events


def test_restart_after_a_fault_keeps_the_log_and_continues(tmp_path, twin):
    cfg = ExciteConfig(seconds=60.0)  # three segments
    with pytest.raises(HardwareFault):
        twin.excite(tmp_path, cfg, SimConfig(faults=Faults(drop_read_at=450)))  # inside segment 1
    first = (tmp_path / "transitions.csv").read_bytes()
    assert finished_segments(tmp_path / "events.jsonl") == {0}
    summary, backend = twin.excite(tmp_path, cfg)
    assert summary["complete"] and summary["done_now"] == 2
    assert (tmp_path / "transitions.csv").read_bytes().startswith(first)  # nothing logged was lost
    assert finished_segments(tmp_path / "events.jsonl") == {0, 1, 2}
    again, _ = twin.excite(tmp_path, cfg)  # complete: nothing more to do
    assert again["done_now"] == 0
    with pytest.raises(ValueError, match="another plan"):
        twin.excite(tmp_path, ExciteConfig(seconds=60.0, prbs_v=1.0))


def test_safety_limit_aborts_the_segment_at_zero_volts(tmp_path, twin):
    safety = SafetyConfig(max_voltage=24.0, pitch_limit=math.radians(20.0))
    cfg = ExciteConfig(seconds=20.0, ops_deg=(35.0,))
    summary, backend = twin.excite(tmp_path, cfg, safety=safety)
    assert summary["aborted"] == [0]
    log = read_transitions(tmp_path / "transitions.csv")
    i = log["safety_stop"].index("1")
    assert float(log["voltage_v"][i + 1]) == 0.0  # the next period is at 0 V
    assert not backend.amp_enabled


def test_cli_excite_runs_and_rejects_bad_input(tmp_path, capsys):
    out = tmp_path / "run"
    assert (
        main(
            [
                "excite",
                "--backend",
                "sim",
                "--no-realtime",
                "--out",
                str(out),
                "--seconds",
                "20",
                "--log-level",
                "WARNING",
            ]
        )
        == 0
    )
    assert (out / "transitions.csv").is_file() and (out / "excite.json").is_file()
    assert (
        main(
            [
                "excite",
                "--backend",
                "sim",
                "--no-realtime",
                "--out",
                str(out),
                "--seconds",
                "40",
                "--log-level",
                "WARNING",
            ]
        )
        == 2
    )
    assert "another plan" in capsys.readouterr().err
    assert main(["excite", "--backend", "sim", "--no-realtime", "--out", str(tmp_path / "x"), "--seconds", "-1"]) == 2
    assert "--seconds" in capsys.readouterr().err
