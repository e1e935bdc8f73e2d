"""Issue 16: the stop sequence always completes, and what was logged is what happened.

Each test injects one failure found on the twin (a failing log write, a second Ctrl-C or a
SIGTERM during the shutdown, a device that stops answering, an encoder slip, an amplifier
trip, an interrupt over the update and the checkpoint) and checks the outcome against what a
safe stop must leave: 0 V written, the amplifier off, the device closed, every step attempted,
and logs that agree with the checkpoint. No test compiles the PPO update: where an update
runs, a stand-in returns the parameters unchanged.
"""

from __future__ import annotations

import csv
import errno
import json
import math
import os
import signal
import threading
import time

import pytest

from aero_jax.hardware import backend as bk
from aero_jax.hardware import train as train_mod
from aero_jax.hardware.host_env import Device
from aero_jax.hardware.logs import DiskFull, read_events
from aero_jax.hardware.realtime import FakeClock
from aero_jax.hardware.safety import PlausibilityCheck, SafetyConfig, safe_stop
from aero_jax.hardware.sim import Faults, SimBackend, SimConfig, parse_fault
from aero_jax.learner import ppo
from aero_jax.store import checkpointer
from aero_jax.task import env as env_lib

TINY = ppo.PPOConfig(n_steps=64, batch_size=16, n_epochs=2, eval_freq=100_000)
PLANT = env_lib.make_params("new_setting+action_penalty").plant
STEPS = ["0 V written", "amplifier disabled", "device closed"]


def _device(sim, events, **safety):
    return Device(sim, sim.clock, SafetyConfig(**safety), None, events)


def _assert_safe(sim):
    assert not sim.amp_enabled and sim.drive == 0.0 and not sim.is_open
    writes = [c for c in sim.calls if c[0] == "write_voltage"]
    assert writes[-1][1] == 0.0


def _drive(device, volts=24.0, n=5):
    for _ in range(n):
        device.period(volts)


# --------------------------------------------------------------------------------------
# 1. The sequence completes whatever fails
# --------------------------------------------------------------------------------------


def test_failing_event_log_cannot_skip_the_stop(twin):
    """ENOSPC on every event write (the disk is full): the motors still get 0 V, the amplifier
    goes off and the device closes; the error that ended the run is the one that surfaces."""
    sim = twin.sim(seed=1)
    events = twin.events()
    device = _device(sim, events)
    with pytest.raises(RuntimeError, match="boom"):
        with device:
            _drive(device)
            assert sim.drive == 24.0
            events.fail_on, events.fail_with = {"*"}, OSError(errno.ENOSPC, "No space left on device")
            raise RuntimeError("boom")
    _assert_safe(sim)


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_second_signal_during_the_stop_is_ignored(signame, twin):
    """A second Ctrl-C (or a SIGTERM) arriving while the amplifier is being disabled: every
    step still runs, the signal is logged as ignored, and the handlers come back after."""
    sig = getattr(signal, signame)

    class SignalOnDisable(SimBackend):
        def disable(self):
            os.kill(os.getpid(), sig)
            time.sleep(0.01)  # let it be handled while this call is still running
            super().disable()

    def term(signum, frame):  # the CLI's SIGTERM handler
        raise SystemExit(128 + signum)

    old_term = signal.signal(signal.SIGTERM, term)
    try:
        sim = SignalOnDisable(PLANT, FakeClock(), SimConfig(seed=1))
        events = twin.events()
        with pytest.raises(KeyboardInterrupt):
            with _device(sim, events) as device:
                _drive(device)
                raise KeyboardInterrupt  # the first Ctrl-C
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        assert signal.getsignal(signal.SIGTERM) is term
    finally:
        signal.signal(signal.SIGTERM, old_term)
    _assert_safe(sim)
    assert [f["step"] for e, f in events.log if e == "shutdown"] == STEPS
    ignored = [f for e, f in events.log if e == "signal_ignored"]
    assert ignored and ignored[0]["signals"] == [signame]


def test_safe_stop_attempts_every_step_even_after_keyboard_interrupt(twin):
    class Backend:
        name = "stub"

        def __init__(self):
            self.done = []

        def write_voltage(self, v):
            raise KeyboardInterrupt  # something raising a BaseException, not an Exception

        def disable(self):
            self.done.append("disable")

        def close(self):
            self.done.append("close")

    be, events = Backend(), twin.events()
    try:
        failed = safe_stop(be, events, "test")
    except KeyboardInterrupt:
        pytest.fail("a KeyboardInterrupt escaped the stop sequence")
    assert failed == ["0 V written"]
    assert be.done == ["disable", "close"]
    # the log comes after the actions
    assert [e for e, _ in events.log][:2] == ["safe_stop", "shutdown_failed"]


def test_a_device_that_stops_answering_is_a_fault_not_a_hang(twin):
    """Every call hangs from read 8 on: the read times out (BackendTimeout), each shutdown step
    is attempted and times out in turn, and the host is free in well under a second."""
    sim = twin.sim(seed=1, faults=Faults(hang_from=8, hang_s=30))
    events = twin.events()
    t0 = time.perf_counter()
    try:
        with pytest.raises(bk.BackendTimeout, match="read"):
            with _device(sim, events, call_timeout_s=0.05) as device:
                _drive(device, n=20)
        assert time.perf_counter() - t0 < 3.0
        failed = [f["step"] for e, f in events.log if e == "shutdown_failed"]
        assert failed == STEPS, "each step attempted, each timed out"
        assert "BackendTimeout" in [f for e, f in events.log if e == "safe_stop"][0]["reason"]
    finally:
        sim.release()  # the abandoned calls return: the device ends disabled and closed
    deadline = time.perf_counter() + 2.0
    while (sim.is_open or sim.amp_enabled) and time.perf_counter() < deadline:
        time.sleep(0.01)
    assert not sim.amp_enabled and not sim.is_open


def test_ctrl_c_twice_while_every_call_hangs(twin):
    """Ctrl-C while a read hangs, a second one during the (hung) shutdown: the sequence still
    attempts every step and returns; the interrupt surfaces once."""
    sim = twin.sim(seed=1, faults=Faults(hang_from=9, hang_s=30))  # after the start's 7 reads
    events = twin.events()
    pid = os.getpid()
    timers = [threading.Timer(0.1, os.kill, (pid, signal.SIGINT)), threading.Timer(0.4, os.kill, (pid, signal.SIGINT))]
    try:
        with pytest.raises(KeyboardInterrupt):
            with _device(sim, events, call_timeout_s=0.3) as device:
                for t in timers:
                    t.start()
                _drive(device, n=10)
        assert [f["step"] for e, f in events.log if e == "shutdown_failed"] == STEPS
        assert any(e == "signal_ignored" for e, _ in events.log)
        assert events.log[-1][0] == "stopped"
    finally:
        for t in timers:
            t.cancel()
        sim.release()


# --------------------------------------------------------------------------------------
# 1b. Plausibility and the amplifier's read-back
# --------------------------------------------------------------------------------------


def test_encoder_slip_is_a_fault_that_ends_the_run(tmp_path, twin):
    """+60 deg for good at read 30: an ImplausibleReading ends the run (not "normal end")."""
    sim = twin.sim(seed=3, faults=Faults(slip_at=30))
    zeros = train_mod._template(TINY)["params"]  # a policy that holds 0 V; no init compile
    setup = twin.train_setup(tmp_path, 64, seed=0, init_params=zeros)
    with pytest.raises(bk.ImplausibleReading, match="jumped"):
        train_mod.train(sim, sim.clock, setup)
    _assert_safe(sim)
    stop = [e for e in read_events(tmp_path / "events.jsonl") if e["event"] == "safe_stop"]
    assert len(stop) == 1 and "ImplausibleReading" in stop[0]["reason"]


def test_plausibility_bounds():
    check = PlausibilityCheck(max_rate=6.0, max_reading=math.radians(125))
    check.update(0.0, 0.0)
    check.update(0.6, 0.1)  # 6 rad/s: the limit
    with pytest.raises(bk.ImplausibleReading):
        check.update(0.6 + math.radians(60), 0.2)
    check.reset()
    check.update(1.0, 0.3)
    check.update(2.0, 1.0)  # 1 rad over 0.7 s after a pause: fine
    with pytest.raises(bk.ImplausibleReading, match="travel"):
        check.update(math.radians(130), 100.0)


def test_no_false_alarm_under_full_bang_bang_drive(twin):
    """24 V bang-bang near the beam's resonance, a 30 % lighter beam, noise and quantisation:
    the fastest the twin moves stays inside the plausibility bound."""
    sim = twin.sim(seed=2, mismatch={"Jp": 0.7, "Dp": 0.5})
    device = _device(sim, twin.events(), pitch_limit=math.radians(89))
    with device:
        for k in range(400):
            device.period(24.0 if (k // 7) % 2 == 0 else -24.0)
    assert device.exit_reason == "normal end"


def test_amplifier_trip_on_the_twin_is_read_back(twin):
    sim = twin.sim(seed=1, faults=Faults(amp_fault_at=6))
    events = twin.events()
    with pytest.raises(bk.AmplifierFault):
        with _device(sim, events) as device:
            _drive(device, n=20)
    _assert_safe(sim)


def test_parse_fault_names_and_reads():
    f = parse_fault("slip@12", parse_fault("hang"))
    assert f.slip_at == 12 and f.hang_from == 20
    assert parse_fault("watchdog@3").overrun_s > 0.5
    with pytest.raises(ValueError, match="valid: drop, stale"):
        parse_fault("melt@3")
    with pytest.raises(ValueError, match="integer >= 0"):
        parse_fault("slip@-1")


# --------------------------------------------------------------------------------------
# 2. What was logged is what happened
# --------------------------------------------------------------------------------------


def _fake_update(on_call=None):
    """A stand-in for ``host_update``: the params unchanged, finite statistics, ``on_call(n)``
    called first (to inject a signal while the "compile" runs)."""
    calls = {"n": 0, "finished": 0}

    def update(config, params, opt_state, *rest):
        calls["n"] += 1
        if on_call is not None:
            on_call(calls["n"])
        time.sleep(0.02)  # the rest of the "compile": a signal arrives inside it
        calls["finished"] += 1
        stats = {"rollout_reward": 0.0, "rollout_voltage": 0.0, "episodes": 0, "finite": True}
        stats.update(loss=0.5, explained_variance=0.0, std=1.0)  # host_update's SB3 values
        return params, opt_state, {"value_loss": 0.5}, stats

    return update, calls


def _metrics(out):
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def _train_steps(path):
    with open(path, newline="") as fh:
        return [int(r["step"]) for r in csv.DictReader(fh) if r["phase"] == "train"]


def test_ctrl_c_during_the_first_update_waits_for_it(tmp_path, monkeypatch, twin):
    """SIGINT while the update "compiles": the update finishes, the checkpoint and its metrics
    line are written, then the interrupt surfaces (the CLI turns it into exit 130)."""
    update, calls = _fake_update(lambda n: os.kill(os.getpid(), signal.SIGINT))
    monkeypatch.setattr(train_mod, "host_update", update)
    sim = twin.sim()
    with pytest.raises(KeyboardInterrupt):
        train_mod.train(sim, sim.clock, twin.train_setup(tmp_path, 128))
    assert calls == {"n": 1, "finished": 1}, "the jitted call was not torn down"
    assert checkpointer.Checkpointer(tmp_path / "checkpoints").latest()["iteration"] == 1
    assert [h["iteration"] for h in _metrics(tmp_path)] == [0]
    _assert_safe(sim)


def test_ctrl_c_over_the_checkpoint_keeps_metrics_in_step(tmp_path, monkeypatch, twin):
    update, _ = _fake_update()
    monkeypatch.setattr(train_mod, "host_update", update)
    real_save = checkpointer.Checkpointer.save

    def save_then_ctrl_c(self, step, tree, meta=None):
        real_save(self, step, tree, meta)
        if step == 128:
            os.kill(os.getpid(), signal.SIGINT)  # arrives while the save is held

    monkeypatch.setattr(checkpointer.Checkpointer, "save", save_then_ctrl_c)
    sim = twin.sim()
    with pytest.raises(KeyboardInterrupt):
        train_mod.train(sim, sim.clock, twin.train_setup(tmp_path, 256))
    latest = checkpointer.Checkpointer(tmp_path / "checkpoints").latest()
    assert latest["iteration"] == 2
    assert [h["iteration"] for h in _metrics(tmp_path)] == [0, 1], "metrics.jsonl agrees with the checkpoint"


def test_abandoned_rollout_is_set_aside_on_resume(tmp_path, monkeypatch, twin, ctrl_c_at_read):
    """Interrupted 20 periods into rollout 2: after the resume transitions.csv holds each
    training step once (1..192), the lost attempt's rows (and its stop row) are in
    transitions.abandoned.csv, and a clean session ends in a ``stop`` row with 0 V."""
    sim = twin.sim()
    arm = ctrl_c_at_read(sim)
    update, _ = _fake_update(lambda n: arm(20))
    monkeypatch.setattr(train_mod, "host_update", update)
    with pytest.raises(KeyboardInterrupt):
        train_mod.train(sim, sim.clock, twin.train_setup(tmp_path, 192))
    lost = _train_steps(tmp_path / "transitions.csv")
    assert lost[-1] > 64 and lost == list(range(1, len(lost) + 1))
    sim2 = twin.sim()
    train_mod.train(sim2, sim2.clock, twin.train_setup(tmp_path, 192, resume=True))
    assert _train_steps(tmp_path / "transitions.csv") == list(range(1, 193))
    assert _train_steps(tmp_path / "transitions.abandoned.csv") == list(range(65, lost[-1] + 1))
    with open(tmp_path / "transitions.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    with open(tmp_path / "transitions.abandoned.csv", newline="") as fh:
        aside = list(csv.DictReader(fh))
    assert [r["phase"] for r in rows].count("stop") == 1 and rows[-1]["phase"] == "stop"
    assert float(rows[-1]["voltage_v"]) == 0.0
    assert aside[-1]["phase"] == "stop" and float(aside[-1]["voltage_v"]) == 0.0
    events = read_events(tmp_path / "events.jsonl")
    moved = [e for e in events if e["event"] == "transitions_set_aside"]
    assert len(moved) == 1 and moved[0]["after_step"] == 64
    # a finished run resumed again moves nothing (its closing rows belong to it)
    train_mod.train(twin.sim(), FakeClock(), twin.train_setup(tmp_path, 192, resume=True))
    assert _train_steps(tmp_path / "transitions.csv") == list(range(1, 193))
    assert [r["phase"] for r in csv.DictReader(open(tmp_path / "transitions.csv"))][-1] == "stop"
    assert [h["iteration"] for h in _metrics(tmp_path)] == [0, 1, 2]


def test_full_disk_stops_the_run_safely(tmp_path, twin):
    """ENOSPC on both logs from transition row 40: the run stops with the error, the device is
    safe, and nothing hides the error."""
    sim = twin.sim()
    with pytest.raises(OSError) as err:
        train_mod.train(sim, sim.clock, twin.train_setup(tmp_path, 64, log_fault=DiskFull(40)))
    assert err.value.errno == errno.ENOSPC
    _assert_safe(sim)
    assert [c[0] for c in sim.calls][-2:] == ["disable", "close"]


def test_nothing_written_when_validation_fails(tmp_path, twin):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match="--steps"):
        train_mod.train(twin.sim(), FakeClock(), twin.train_setup(out, 0))
    assert not out.exists()
