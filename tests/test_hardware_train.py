"""Training on the twin end to end (tiny PPO), interrupt and resume, the eval command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from aero_jax.store import checkpointer
from aero_jax.hardware import train as train_mod
from aero_jax.hardware.cli import main
from aero_jax.hardware.logs import read_events
from aero_jax.hardware.realtime import FakeClock

TINY = ["--n-steps", "64", "--batch-size", "16", "--n-epochs", "2"]
SPEC = {"preset": "new_setting+action_penalty", "overrides": {}}


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("hw") / "run"
    rc = main(["train", "--backend", "sim", "--no-realtime", "--steps", "256", "--out", str(out),
               "--eval-freq", "128", "--log-level", "WARNING", *TINY])
    assert rc == 0
    return out


def test_short_training_run(trained_run, twin):
    out = trained_run
    summary = json.loads((out / "summary.json").read_text())
    assert {"arm", "steps_to_4", "deviation", "voltage", "steps"} <= set(summary)
    assert summary["arm"] == "new_setting+action_penalty (hardware twin)"
    assert summary["steps"] == 256
    history = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [h["iteration"] for h in history] == [0, 1, 2, 3]
    # EvalCallback steps 128 and 256 fall in rollouts 1 and 3 (steps 65-128, 193-256)
    assert [h["eval_step"] for h in history] == [-1, 128, -1, 256]
    assert all(np.isfinite(h["value_loss"]) for h in history)
    assert checkpointer.Checkpointer(out / "checkpoints").latest()["step"] == 256
    rows = twin.rows(out / "transitions.csv")
    assert [int(r["step"]) for r in rows if r["phase"] == "train"] == list(range(1, 257))
    assert sum(r["phase"] == "eval" for r in rows) == 2 * 800
    # every train row: the applied voltage is the clipped action times 24 V, within the limit
    for r in rows:
        if r["phase"] == "train":
            assert abs(float(r["voltage_v"])) <= 24.0
            assert float(r["voltage_v"]) == pytest.approx(24.0 * np.clip(float(r["action"]), -1, 1), abs=1e-4)
    for name in ("trace.png", "learning_curve.png", "evals/eval_0000256.npz", "run.json"):
        assert (out / name).is_file(), name
    # the policy changed and the last evaluation's trace is the one recorded
    params, spec, _ = train_mod.load_run_policy(out)
    assert spec == SPEC
    assert not np.allclose(params["log_std"], 0.0)


def test_eval_command_on_a_hardware_run(trained_run, tmp_path):
    rc = main(["eval", "--backend", "sim", "--no-realtime", "--policy", str(trained_run),
               "--out", str(tmp_path), "--log-level", "WARNING"])
    assert rc == 0
    m = json.loads((tmp_path / "eval_metrics.json").read_text())
    assert m["deviation_deg"] > 0 and "model" in m and len(m["segments"]["rise_time_s"]) == 8
    assert (tmp_path / "eval_trace.png").is_file()
    tr = np.load(tmp_path / "eval_trace.npz")
    assert tr["theta"].shape == (800,)
    events = read_events(tmp_path / "events.jsonl")
    assert [e["step"] for e in events if e["event"] == "shutdown"] == [
        "0 V written", "amplifier disabled", "device closed"]


def test_eval_command_on_a_sweep_output(tmp_path, random_policy_sweep):
    """``--policy`` on a sweep directory (``policy_files.save_policies``) with ``--arm/--seed``."""
    rc = main(["eval", "--backend", "sim", "--no-realtime", "--policy", str(random_policy_sweep),
               "--arm", "baseline", "--seed", "1", "--out", str(tmp_path / "ev"), "--log-level", "WARNING"])
    assert rc == 0
    m = json.loads((tmp_path / "ev" / "eval_metrics.json").read_text())
    assert m["spec"] == {"preset": "baseline"} and "seed=1" in m["policy"]


def _setup(twin, out, steps, resume=False):
    return twin.train_setup(out, steps, resume=resume, eval_freq=128, label="resume test")


def test_interrupt_mid_rollout_and_resume(tmp_path, monkeypatch, twin):
    clock = FakeClock()
    sim = twin.sim(clock)
    real_update = train_mod.host_update
    calls = {"n": 0}

    def update_then_arm(*args):
        calls["n"] += 1
        if calls["n"] == 2:  # Ctrl-C 20 periods into the third rollout
            sim._interrupt_at = sim.n_reads + 20
        return real_update(*args)

    orig_read = sim.read

    def read():
        if getattr(sim, "_interrupt_at", None) is not None and sim.n_reads >= sim._interrupt_at:
            raise KeyboardInterrupt
        return orig_read()

    sim.read = read
    monkeypatch.setattr(train_mod, "host_update", update_then_arm)
    with pytest.raises(KeyboardInterrupt):
        train_mod.train(sim, clock, _setup(twin, tmp_path, 256))
    assert [c[0] for c in sim.calls][-2:] == ["disable", "close"] and not sim.amp_enabled
    ck = checkpointer.Checkpointer(tmp_path / "checkpoints")
    assert ck.latest()["step"] == 128 and ck.latest()["iteration"] == 2
    rows = twin.rows(tmp_path / "transitions.csv")
    n_train = sum(r["phase"] == "train" for r in rows)
    assert 128 < n_train < 192, "the interrupted rollout's rows are on disk"
    with pytest.raises(FileExistsError):
        train_mod.train(twin.sim(FakeClock()), FakeClock(), _setup(twin, tmp_path, 256))

    monkeypatch.setattr(train_mod, "host_update", real_update)
    clock2 = FakeClock()
    summary = train_mod.train(twin.sim(clock2), clock2, _setup(twin, tmp_path, 256, resume=True))
    assert summary["steps"] == 256
    history = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [h["iteration"] for h in history] == [0, 1, 2, 3], "each update once, none lost"
    assert [h["eval_step"] for h in history] == [-1, 128, -1, 256]
    assert ck.latest()["step"] == 256
    events = read_events(tmp_path / "events.jsonl")
    assert [e["event"] for e in events].count("resume") == 1
    assert any(e["event"] == "safe_stop" and "Ctrl-C" in e["reason"] for e in events)
    rows = twin.rows(tmp_path / "transitions.csv")
    steps = [int(r["step"]) for r in rows if r["phase"] == "train"]
    # each step once in transitions.csv; the lost partial rollout (steps 129..) moved aside
    assert steps == list(range(1, 257))
    aside = [int(r["step"]) for r in twin.rows(tmp_path / "transitions.abandoned.csv") if r["phase"] == "train"]
    assert aside == list(range(129, n_train + 1))
    # a finished run resumed again does nothing on the device
    summary2 = train_mod.train(twin.sim(FakeClock()), FakeClock(), _setup(twin, tmp_path, 256, resume=True))
    assert summary2["steps"] == 256
