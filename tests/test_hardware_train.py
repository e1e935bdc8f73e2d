"""Training on the twin end to end (tiny PPO), interrupt and resume, the eval command."""

from __future__ import annotations

import csv
import json
import logging

import numpy as np
import pytest

from aero_jax.hardware import train as train_mod
from aero_jax.hardware.cli import main
from aero_jax.hardware.logs import read_events
from aero_jax.hardware.realtime import FakeClock
from aero_jax.store import checkpointer, scalar_log

TINY = ["--n-steps", "64", "--batch-size", "16", "--n-epochs", "2"]
SPEC = {"preset": "new_setting+action_penalty", "overrides": {}}


RUN = ["--steps", "256", "--eval-freq", "128", "--log-level", "WARNING", *TINY]
"""The module's training run: 4 rollouts of 64, evaluations at 128 and 256."""


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("hw") / "run"
    rc = main(["train", "--backend", "sim", "--no-realtime", "--out", str(out), *RUN])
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
    rc = main(
        [
            "eval",
            "--backend",
            "sim",
            "--no-realtime",
            "--policy",
            str(trained_run),
            "--out",
            str(tmp_path),
            "--log-level",
            "WARNING",
        ]
    )
    assert rc == 0
    m = json.loads((tmp_path / "eval_metrics.json").read_text())
    assert m["deviation_deg"] > 0 and "model" in m and len(m["segments"]["rise_time_s"]) == 8
    assert (tmp_path / "eval_trace.png").is_file()
    tr = np.load(tmp_path / "eval_trace.npz")
    assert tr["theta"].shape == (800,)
    events = read_events(tmp_path / "events.jsonl")
    assert [e["step"] for e in events if e["event"] == "shutdown"] == [
        "0 V written",
        "amplifier disabled",
        "device closed",
    ]


def test_eval_command_on_a_sweep_output(tmp_path, random_policy_sweep):
    """``--policy`` on a sweep directory (``policy_files.save_policies``) with ``--arm/--seed``."""
    rc = main(
        [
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
            str(tmp_path / "ev"),
            "--log-level",
            "WARNING",
        ]
    )
    assert rc == 0
    m = json.loads((tmp_path / "ev" / "eval_metrics.json").read_text())
    assert m["spec"] == {"preset": "baseline"} and "seed=1" in m["policy"]


def _setup(twin, out, steps, resume=False):
    return twin.train_setup(out, steps, resume=resume, eval_freq=128, label="resume test")


def test_interrupt_mid_rollout_and_resume(tmp_path, monkeypatch, twin, ctrl_c_at_read):
    clock = FakeClock()
    sim = twin.sim(clock)
    real_update = train_mod.host_update
    calls = {"n": 0}
    arm = ctrl_c_at_read(sim)

    def update_then_arm(*args):
        calls["n"] += 1
        if calls["n"] == 2:  # Ctrl-C 20 periods into the third rollout
            arm(20)
        return real_update(*args)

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


# --------------------------------------------------------------------------------------
# Issue 23: the live logs (progress.csv, tb/) and the progress line
# --------------------------------------------------------------------------------------


def _events(run_dir) -> dict:
    """``{tag: [(step, value)]}`` of a TensorBoard run directory, read with TensorBoard's reader."""
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    acc = ea.EventAccumulator(str(run_dir), size_guidance={ea.SCALARS: 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _progress(out, drop=("time/fps",)) -> list[dict]:
    with open(out / "progress.csv", newline="") as fh:
        return [{k: v for k, v in row.items() if k not in drop} for row in csv.DictReader(fh)]


def _history(out) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_training_writes_the_sweeps_live_logs(trained_run):
    from aero_jax.sweep import live_log

    out, history = trained_run, _history(trained_run)
    rows = _progress(out, drop=())
    assert list(rows[0])[: len(live_log.COLUMNS)] == live_log.COLUMNS  # the sweep's columns first
    assert [int(r["env_steps"]) for r in rows] == [64, 128, 192, 256]
    assert {r["arm"] for r in rows} == {"new_setting+action_penalty (hardware twin)"} and rows[0]["seed"] == "0"
    assert [r["eval/mean_deviation_deg"] != "" for r in rows] == [False, True, False, True]
    ev = _events(out / "tb")
    assert set(ev) == set(train_mod.LIVE_TAGS)
    assert [s for s, _ in ev["train/value_loss"]] == [64, 128, 192, 256]
    np.testing.assert_allclose([v for _, v in ev["train/value_loss"]], [h["value_loss"] for h in history], rtol=1e-6)
    np.testing.assert_allclose([v for _, v in ev["train/entropy_loss"]], [-h["entropy"] for h in history], rtol=1e-6)
    assert [s for s, _ in ev["eval/mean_deviation_deg"]] == [128, 256]
    assert ev["eval/mean_deviation_deg"][-1][1] == pytest.approx(history[-1]["eval_deviation"], rel=1e-6)
    summary = json.loads((out / "summary.json").read_text())
    assert sum(v for _, v in ev["rollout/safety_stops"]) == summary["safety_stops"]


def test_the_device_logs_sb3s_update_values(trained_run):
    """``train/loss``, ``train/explained_variance`` and ``train/std`` as the study logs them, from
    the same learner: each update's record read back from the events, ``train/std`` of the last
    update against ``mean(exp(log_std))`` of the checkpointed parameters."""
    out, history = trained_run, _history(trained_run)
    ev = _events(out / "tb")
    for tag, name in (("train/loss", "loss"), ("train/explained_variance", "explained_variance"), ("train/std", "std")):
        assert [s for s, _ in ev[tag]] == [64, 128, 192, 256]
        np.testing.assert_allclose([v for _, v in ev[tag]], [h[name] for h in history], rtol=1e-6)
    ck = checkpointer.Checkpointer(out / "checkpoints")
    log_std = np.asarray(checkpointer.orbax_restore(ck.directory / ck.latest()["path"])["params"]["log_std"])
    assert ev["train/std"][-1][1] == pytest.approx(float(np.mean(np.exp(log_std))), rel=1e-6)
    assert "rollout/ep_rew_mean" not in ev  # the study's only


@pytest.mark.parametrize("kill_in", [2, 4], ids=["second update", "last update"])
def test_a_run_killed_between_checkpoint_and_live_log_resumes_to_whole_logs(
    trained_run, tmp_path, monkeypatch, kill_in
):
    """A kill after update ``kill_in``'s checkpoint, halfway through its log row: the resume
    rewrites the logs from the checkpoint's history, so every step is there once. Killed after the
    last update, the logs equal the uninterrupted run's; killed earlier, the steps up to the
    checkpoint are the uninterrupted run's and the rest the resumed session's (the twin starts a
    new session at rest, as a real beam would)."""
    real_append = scalar_log.ScalarLog.append
    calls = []

    def killed(self, rows):
        calls.append(1)
        if len(calls) == kill_in:
            with open(self.out / scalar_log.PROGRESS, "a") as fh:
                fh.write("new_setting+action_penalty (hardware twin),0,1,12")
            raise KeyboardInterrupt
        real_append(self, rows)

    monkeypatch.setattr(scalar_log.ScalarLog, "append", killed)
    out = tmp_path / "run"
    argv = ["train", "--backend", "sim", "--no-realtime", "--out", str(out), *RUN]
    assert main(argv) == 130
    monkeypatch.setattr(scalar_log.ScalarLog, "append", real_append)
    assert main([*argv, "--resume"]) == 0
    got, want = _events(out / "tb"), _events(trained_run / "tb")
    got.pop("time/fps"), want.pop("time/fps")
    assert {tag: [s for s, _ in v] for tag, v in got.items()} == {tag: [s for s, _ in v] for tag, v in want.items()}
    if kill_in == 4:
        assert got == want
        assert _progress(out) == _progress(trained_run)
        return
    assert {tag: [e for e in v if e[0] <= 128] for tag, v in got.items()} == {
        tag: [e for e in v if e[0] <= 128] for tag, v in want.items()
    }
    assert _progress(out)[:2] == _progress(trained_run)[:2]
    history = _history(out)
    assert [h["iteration"] for h in history] == [0, 1, 2, 3]
    rows = [train_mod.live_row(h, "x", 0, 64) for h in history]  # what the record says, step by step
    for tag, events in got.items():
        assert events == [
            (r.step, pytest.approx(r.values[tag], rel=1e-6)) for r in rows if not np.isnan(r.values[tag])
        ], tag


def test_progress_lines_give_an_eta_and_count_the_safety_stops(tmp_path, twin, caplog):
    """One line per update (steps done of the total, elapsed, ETA, the rollout's safety stops);
    a safety stop while learning is expected: in events.jsonl and counted, not a warning."""
    caplog.set_level(logging.DEBUG, logger="aero_jax.hardware")
    clock = FakeClock()
    summary = train_mod.train(twin.sim(clock), clock, twin.train_setup(tmp_path, 256, eval_freq=128))
    records = [r for r in caplog.records if r.name == "aero_jax.hardware"]
    lines = [r.getMessage() for r in records if r.getMessage().startswith("iteration ")]
    assert [line.split(":")[0] for line in lines] == [f"iteration {k}/4" for k in (1, 2, 3, 4)]
    assert all("elapsed" in line and "ETA" in line and "steps/s" in line for line in lines)
    assert lines[-1].startswith("iteration 4/4: 256/256 steps (100%)") and "ETA 0:00:00" in lines[-1]
    stops = [
        e
        for e in read_events(tmp_path / "events.jsonl")
        if e["event"] == "motors_stopped" and e["why"] == "safety pitch limit"
    ]
    assert len(stops) == summary["safety_stops"] > 0
    assert sum(int(line.split(" safety stops")[0].rsplit(" ", 1)[1]) for line in lines) == summary["safety_stops"]
    assert not [r.getMessage() for r in records if r.levelno >= logging.WARNING]
