"""The twin's sensor, actuator and fault models, and the real-time ticker."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from aero_jax.hardware.backend import OverrunLimitExceeded, WatchdogExpired
from aero_jax.hardware.realtime import FakeClock, RealClock, Ticker
from aero_jax.hardware.sim import RAD_PER_COUNT, Faults, SimBackend, SimConfig
from aero_jax.task import env as env_lib

PLANT = env_lib.make_params("baseline").plant


def _run(cfg, volts, clock=None):
    clock = clock or FakeClock()
    sim = SimBackend(PLANT, clock, cfg)
    sim.open()
    sim.enable()
    out = []
    for k, v in enumerate(volts):
        sim.write_voltage(v)
        clock.sleep_until((k + 1) * 0.1)
        out.append(sim.read())
    return sim, out


def test_encoder_quantisation_and_noise():
    _, readings = _run(SimConfig(sensor_noise_std=0.0, latency_s=0.0), [8.0] * 30)
    for r in readings:
        assert r.counts == round(r.pitch / RAD_PER_COUNT)
        assert r.pitch == pytest.approx(r.counts * 2 * math.pi / 2880)
    assert readings[-1].pitch > math.radians(5)  # it moved
    _, rest = _run(SimConfig(sensor_noise_std=math.radians(1.0), quantize=False, latency_s=0.0), [0.0] * 400)
    assert np.degrees(np.std([r.pitch for r in rest])) == pytest.approx(1.0, rel=0.15)


def test_parameter_mismatch_changes_the_response():
    _, nominal = _run(SimConfig.ideal(), [10.0] * 10)
    _, heavy = _run(SimConfig.ideal(mismatch={"Jp": 2.0}), [10.0] * 10)
    assert heavy[-1].pitch < 0.8 * nominal[-1].pitch
    with pytest.raises(ValueError, match="unknown Aero2Params field"):
        SimBackend(PLANT, FakeClock(), SimConfig(mismatch={"Jpp": 2.0}))


def test_watchdog_and_amplifier_gate():
    clock = FakeClock()
    sim = SimBackend(PLANT, clock, SimConfig.ideal(watchdog_timeout=0.5))
    sim.open()
    sim.write_voltage(12.0)
    clock.sleep_until(0.3)
    assert sim.read().pitch == 0.0 and sim.drive == 0.0, "the amplifier is off until enable()"
    sim.enable()
    sim.write_voltage(12.0)
    clock.sleep_until(0.7)
    sim.read()  # reloads the watchdog at 0.7
    assert sim.drive == 12.0
    clock.sleep_until(1.3)  # 0.6 s without a read
    with pytest.raises(WatchdogExpired):
        sim.read()
    assert sim.drive == 0.0 and not sim.amp_enabled
    assert [c[0] for c in sim.calls][-2] == "watchdog_expired"


def test_stale_and_stuck_faults():
    sim, r = _run(SimConfig.ideal(faults=Faults(stale_from=5, stale_count=2, stuck_from=10)), [10.0] * 20)
    assert r[5] is r[4] and r[6] is r[4] and r[7].stamp > r[4].stamp
    assert len({x.pitch for x in r[10:]}) == 1 and sim.state[0] > r[10].pitch + 0.01


def test_fake_clock_ticker_deadlines_and_overruns():
    clock = FakeClock()
    seen = []
    t = Ticker(clock, 0.1, max_overruns=2, on_overrun=lambda k, late: seen.append(round(late, 6)))
    t.start()
    for k in range(3):
        assert not t.wait().overrun
        assert clock.now() == pytest.approx(0.1 * (k + 1))
    clock.stall(0.15)  # the work of this period took 150 ms
    tick = t.wait()
    assert tick.overrun and tick.late_s == pytest.approx(0.05) and seen == [0.05]
    assert clock.now() == pytest.approx(0.45)  # no sleep after an overrun ...
    t.wait()
    assert clock.now() == pytest.approx(0.55)  # ... and the schedule re-anchored there
    clock.stall(0.2)
    t.wait()
    clock.stall(0.2)
    with pytest.raises(OverrunLimitExceeded):
        t.wait()
    t.new_phase()
    assert t.overruns_phase == 0 and t.overruns_total == 3


def test_real_clock_ticker_counts_compute_time():
    clock = RealClock()
    t = Ticker(clock, 0.05, max_overruns=100)
    t.start()
    t0 = time.perf_counter()
    for _ in range(6):
        time.sleep(0.01)  # the agent's compute time is inside the period
        t.wait()
    elapsed = time.perf_counter() - t0
    assert 0.3 - 1e-3 <= elapsed < 0.3 + 0.04
    time.sleep(0.08)  # longer than the period
    assert t.wait().overrun and t.overruns_total >= 1
