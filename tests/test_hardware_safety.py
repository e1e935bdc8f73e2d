"""Every way a run can end on the device ends in the safe stop, with the logs intact.

Faults are injected into the twin (``sim.Faults``) early in the first rollout, before any PPO
update, so these tests need no compilation. For each: the right error surfaces, 0 V is the
last voltage written, then the amplifier is disabled, then the device is closed (nothing
after), the event log names the reason, and the transition log parses with one complete row
per period that ran.
"""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from aero_jax.hardware import backend as bk
from aero_jax.hardware.host_env import Device, HostEnv
from aero_jax.hardware.logs import TRANSITION_COLUMNS, read_events
from aero_jax.hardware.realtime import FakeClock
from aero_jax.hardware.safety import SafetyConfig
from aero_jax.hardware.sim import Faults, SimBackend, SimConfig
from aero_jax.hardware.train import TrainSetup, train
from aero_jax.learner import ppo
from aero_jax.task import env as env_lib

SPEC = {"preset": "new_setting+action_penalty", "overrides": {}}
TINY = ppo.PPOConfig(n_steps=64, batch_size=16, n_epochs=2, eval_freq=100_000)


class RaisingSim(SimBackend):
    """The twin, raising ``error`` at read number ``at_read`` or write number ``at_write``."""

    def __init__(self, *a, error=KeyboardInterrupt, at_read=None, at_write=None, **kw):
        super().__init__(*a, **kw)
        self.error, self.at_read, self.at_write, self.writes = error, at_read, at_write, 0

    def read(self):
        if self.at_read is not None and self.n_reads == self.at_read:
            self.n_reads += 1
            raise self.error("injected")
        return super().read()

    def write_voltage(self, v):
        self.writes += 1
        if self.at_write is not None and self.writes == self.at_write:
            raise self.error("injected")
        super().write_voltage(v)


def run_with(tmp_path, faults=None, safety=None, cls=SimBackend, **kw):
    clock = FakeClock()
    ep = env_lib.make_params(SPEC["preset"])
    sim = cls(ep.plant, clock, SimConfig(faults=faults or Faults(), seed=3), **kw)
    setup = TrainSetup(
        out=tmp_path, steps=128, spec=SPEC, config=TINY, safety=safety or SafetyConfig(), seed=0, label="fault test"
    )
    return sim, setup, clock


def check_safe_stop(sim, out, reason_part):
    names = [c[0] for c in sim.calls]
    assert names[-2:] == ["disable", "close"], names[-6:]
    writes = [c for c in sim.calls if c[0] == "write_voltage"]
    assert writes[-1][1] == 0.0, "0 V is the last voltage written"
    assert not sim.amp_enabled and sim.drive == 0.0 and not sim.is_open
    events = read_events(out / "events.jsonl")
    stop = [e for e in events if e["event"] == "safe_stop"]
    assert len(stop) == 1 and reason_part in stop[0]["reason"], stop
    shut = [e["step"] for e in events if e["event"] == "shutdown"]
    assert shut == ["0 V written", "amplifier disabled", "device closed"]
    assert events[-1]["event"] == "stopped"
    # the transition log: a header and complete rows only, train steps 1..n in order
    text = (out / "transitions.csv").read_text()
    assert text.endswith("\n")
    rows = list(csv.reader(text.splitlines()))
    assert rows[0] == list(TRANSITION_COLUMNS)
    assert all(len(r) == len(TRANSITION_COLUMNS) for r in rows[1:])
    train_steps = [int(r[2]) for r in rows[1:] if r[0] == "train"]
    assert train_steps == list(range(1, len(train_steps) + 1))
    # the final 0 V write is the log's last row
    assert rows[-1][0] == "stop" and float(rows[-1][TRANSITION_COLUMNS.index("voltage_v")]) == 0.0
    return rows


FAULTS = {
    "dropped read": (Faults(drop_read_at=30), bk.SensorReadError, {}),
    "stale read": (Faults(stale_from=30, stale_count=3), bk.StaleReadError, {}),
    "stuck sensor": (Faults(stuck_from=20), bk.StuckSensorError, {"stuck_steps": 15, "model_check_steps": 0}),
    # (from read 17 on the run drives: the start-up check, the hold and the start-up settle come first)
    "timing overruns": (
        Faults(overrun_from=35, overrun_count=10, overrun_s=0.25),
        bk.OverrunLimitExceeded,
        {"max_overruns": 3},
    ),
    "watchdog expiry": (Faults(overrun_from=35, overrun_count=1, overrun_s=0.8), bk.WatchdogExpired, {}),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_injected_fault_ends_in_safe_stop(tmp_path, name):
    faults, error, safety_kw = FAULTS[name]
    sim, setup, _ = run_with(tmp_path, faults, SafetyConfig(**safety_kw))
    with pytest.raises(error):
        train(sim, sim.clock, setup)
    rows = check_safe_stop(sim, tmp_path, error.__name__)
    assert sum(r[0] == "train" for r in rows[1:]) >= 10, "the run got going before the fault"
    if name == "timing overruns":
        events = read_events(tmp_path / "events.jsonl")
        assert sum(e["event"] == "overrun" for e in events) == 4  # the 4th exceeds the limit of 3


def test_ctrl_c_mid_rollout(tmp_path):
    sim, setup, clock = run_with(tmp_path, cls=RaisingSim, error=KeyboardInterrupt, at_read=40)
    with pytest.raises(KeyboardInterrupt):
        train(sim, clock, setup)
    check_safe_stop(sim, tmp_path, "Ctrl-C")


def test_exception_in_the_loop(tmp_path):
    sim, setup, clock = run_with(tmp_path, cls=RaisingSim, error=RuntimeError, at_write=40)
    with pytest.raises(RuntimeError):
        train(sim, clock, setup)
    check_safe_stop(sim, tmp_path, "RuntimeError")


# --------------------------------------------------------------------------------------
# Limits
# --------------------------------------------------------------------------------------


def _env(twin, safety, preset="new_setting+action_penalty"):
    clock = FakeClock()
    ep = env_lib.make_params(preset)
    sim = SimBackend(ep.plant, clock, SimConfig.ideal(watchdog_timeout=0))
    events = twin.events()
    device = Device(sim, clock, safety, None, events)
    return sim, device, HostEnv(device, ep, seed=0), events


def test_voltage_clamped_to_user_limit_and_nan_gives_zero(twin):
    sim, device, env, _ = _env(twin, SafetyConfig(max_voltage=10.0, pitch_limit=math.radians(80)))
    with device:
        env.start_episode(settle=None)
        assert env.step(np.float32(1.0)).voltage == pytest.approx(10.0)  # 24 V asked
        assert sim.commanded == pytest.approx(10.0)
        assert env.step(np.float32(-3.0)).voltage == pytest.approx(-10.0)
        assert env.step(np.float32(np.nan)).voltage == 0.0
    with pytest.raises(ValueError):
        SafetyConfig(max_voltage=30.0)


@pytest.mark.parametrize("mode", ["terminate", "truncate"])
def test_pitch_limit_stops_motors_at_once_and_ends_the_episode(mode, twin):
    sim, device, env, events = _env(twin, SafetyConfig(pitch_limit=math.radians(45.0), stop_mode=mode))
    with device:
        env.start_episode(settle=None)
        for _ in range(200):
            target = float(env.target)
            res = env.step(np.float32(1.0))  # full voltage: up to the limit
            if res.done:
                break
        assert res.safety_stop and abs(res.theta) >= math.radians(45.0)
        assert sim.commanded == 0.0, "0 V written in the same period, before the next action"
        assert any(e == "motors_stopped" for e, _ in events.log)
        base = -abs(res.theta - target) - 0.25 * res.penalty
        if mode == "terminate":  # the formulation's termination, scaling capped at 100 steps
            assert res.terminated and not res.truncated
            assert res.reward == pytest.approx(100.0 * base, rel=1e-5)
        else:  # a bootstrapped time limit with the ordinary reward
            assert res.truncated and not res.terminated
            assert res.reward == pytest.approx(base, rel=1e-5)
        assert env.reset_mode(after_safety_stop=True) == "recover"
        obs = env.start_episode(settle="recover")
        assert abs(device.theta) <= math.radians(40.0) and env.time == 0
        assert obs.shape == (3,)


def test_device_exit_on_open_failure_still_closes(twin):
    class FailingOpen(SimBackend):
        def enable(self):
            raise bk.SensorReadError("amplifier fault at start-up")

    clock = FakeClock()
    sim = FailingOpen(env_lib.make_params("baseline").plant, clock, SimConfig())
    events = twin.events()
    with pytest.raises(bk.SensorReadError):
        with Device(sim, clock, SafetyConfig(), None, events):
            pass
    assert [c[0] for c in sim.calls][-2:] == ["disable", "close"]


# --------------------------------------------------------------------------------------
# Issue 27: a wrong zero, recoveries that never succeed, a stuck sensor caught within a second
# --------------------------------------------------------------------------------------


def _driven(sim) -> list[float]:
    return [c[1] for c in sim.calls if c[0] == "write_voltage" and c[1] != 0.0]


def test_a_zero_that_disagrees_with_the_beam_at_rest_is_refused_at_start(twin):
    """``--fault slip@0``: from the first read on the encoder reads 60 deg more than the beam.
    The old start accepted it (eval and train exited 0; train drove 768 safety stops)."""
    sim = twin.sim(faults=Faults(slip_at=0))
    with pytest.raises(bk.ZeroMismatch, match="zero disagrees"):
        with Device(sim, sim.clock, SafetyConfig(), None, twin.events()):
            pass
    assert _driven(sim) == [] and not sim.is_open and not sim.amp_enabled


def test_a_beam_moving_when_it_was_zeroed_is_refused_at_start(twin):
    sim = twin.sim(initial_theta=math.radians(20.0))  # zeroed at 20 deg: the beam falls back to rest
    with pytest.raises(bk.ZeroMismatch, match="not at rest|reads"):
        with Device(sim, sim.clock, SafetyConfig(), None, twin.events()):
            pass
    assert _driven(sim) == []


def test_a_beam_at_rest_passes_the_zero_check_and_it_is_logged(twin):
    sim = twin.sim()
    events = twin.events()
    with Device(sim, sim.clock, SafetyConfig(), None, events):
        pass
    assert [f["periods"] for e, f in events.log if e == "zero_checked"] == [5]


def test_settle_timeouts_in_a_row_end_the_run(twin):
    """A wrong zero that the start did not see (its check off here): 0 V never brings the beam to
    where the encoder says rest is. The run used to retry for ever (769 settle timeouts,
    46,217 s of device time); ``max_settle_timeouts`` in a row end it."""
    sim = twin.sim(faults=Faults(slip_at=0))
    device = Device(sim, sim.clock, SafetyConfig(zero_tol=0.0, settle_timeout_steps=50), None, twin.events())
    with pytest.raises(bk.RecoveryLimitExceeded, match="2 settle timeouts in a row"):
        with device:
            assert device.settle() is False  # the first one is logged and the run goes on
            device.settle()
    assert not sim.is_open


def test_quick_safety_stops_in_a_row_end_the_run_and_a_real_episode_breaks_the_streak(twin):
    sim = twin.sim()
    device = Device(sim, sim.clock, SafetyConfig(max_quick_stops=3), None, twin.events())
    with pytest.raises(bk.RecoveryLimitExceeded, match="3 safety stops in a row"):
        with device:
            device.count_safety_stop(0)
            device.count_safety_stop(1)
            device.count_safety_stop(50)  # a stop late in its episode: learning, not a wrong zero
            device.count_safety_stop(0)
            device.count_safety_stop(0)
            assert device.quick_stops_in_a_row == 2
            device.count_safety_stop(2)


def test_a_stuck_sensor_is_caught_within_a_second_of_a_drive_change(twin):
    """The encoder freezes, then the drive steps to 10 V: the beam climbs blind. The old check (the
    voltage's std over 50 periods) needed 5 s of varying drive and missed a steady one; the eval
    probe of issue 27 drove the beam to 34 deg for 30 s before it stopped."""
    sim = twin.sim(sensor_noise_std=0.0, faults=Faults(stuck_from=20))
    device = Device(sim, sim.clock, SafetyConfig(model_check_steps=0), None, twin.events())  # the fast check alone
    with pytest.raises(bk.StuckSensorError, match="mean drive moved"):
        with device:
            for k in range(200):
                device.period(0.0 if k < 30 else 10.0)
    assert k - 30 <= 10, f"caught {k - 30} periods after the step"


@pytest.mark.parametrize(
    "drive",
    [
        "square 4 V at 5 Hz",
        "square 24 V at 5 Hz",
        "random 24 V",
        "steps of 3 V",
        "inside a 2 V dead band",
        "a steady hold",
        "a PD controller",
    ],
)
def test_the_fast_stuck_check_raises_no_false_alarm_on_a_working_sensor(drive, twin):
    rng = np.random.default_rng(0)
    fn = {
        "square 4 V at 5 Hz": lambda k, d: 4.0 if k % 2 else -4.0,
        "square 24 V at 5 Hz": lambda k, d: 24.0 if k % 2 else -24.0,
        "random 24 V": lambda k, d: rng.uniform(-24, 24),
        "steps of 3 V": lambda k, d: [0.0, 3.0, 0.0, -3.0][(k // 20) % 4],
        "inside a 2 V dead band": lambda k, d: [1.5, -1.5][(k // 20) % 2],
        "a steady hold": lambda k, d: 2.0,
        "a PD controller": lambda k, d: 20 * (0.3 - d.theta) - 100 * (d.theta - d.prev_theta),
    }[drive]
    plant = twin.plant().replace(dead_zone=2.0) if "dead band" in drive else None
    sim = twin.sim(plant=plant, sensor_noise_std=0.0)
    device = Device(sim, sim.clock, SafetyConfig(stuck_steps=0), None, twin.events())  # the fast check alone
    with device:
        for k in range(400):
            if abs(device.period(fn(k, device))) > math.radians(50):
                device.stop_motors("test")
                device.settle(mode="recover")
