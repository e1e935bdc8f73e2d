"""Issue 38, the device side's third round: a blind beam, a hang-up, a held beam at start-up,
resumes that change the safety settings, two runs in one directory, and the messages.

The faults are injected into the twin (a frozen encoder, a beam held still while it is zeroed)
and into the fake HIL (``tests/test_hardware_quanser.py`` holds the partial stop failure).
"""

from __future__ import annotations

import math
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from aero_jax.hardware import backend as bk
from aero_jax.hardware.cli import main
from aero_jax.hardware.device_eval import run_device_eval
from aero_jax.hardware.host_env import Device
from aero_jax.hardware.logs import read_events
from aero_jax.hardware.model_check import ModelCheck
from aero_jax.hardware.policy_np import NumpyPolicy
from aero_jax.hardware.safety import SafetyConfig
from aero_jax.hardware.sim import Faults, SimBackend
from aero_jax.learner import policy_files
from aero_jax.task import env as env_lib

REPO = Path(__file__).resolve().parent.parent
REFERENCE = REPO / "results" / "reference" / "ablations"
ARM = "new_setting+action_penalty"
SIM = ["--backend", "sim", "--no-realtime", "--log-level", "ERROR"]


def _reference_policy(seed: int = 0):
    lp = policy_files.load_policy(REFERENCE, ARM, seed)
    spec = policy_files.read_policies_index(REFERENCE)["specs"][ARM]
    return NumpyPolicy(lp.params), env_lib.make_params(spec["preset"], **spec.get("overrides", {}))


class _Recorder:
    """Wraps the twin's ``read``: every read's true and reported pitch [rad] and the drive [V]."""

    def __init__(self, sim):
        self.rows = []
        inner = sim.read

        def read():
            r = inner()
            self.rows.append((sim.n_reads - 1, sim.state[0] - sim._zero, r.pitch, sim.drive))
            return r

        sim.read = read


# --------------------------------------------------------------------------------------
# Item 1: a frozen encoder under a constant drive
# --------------------------------------------------------------------------------------


def test_a_frozen_encoder_under_a_constant_drive_is_caught_by_the_model(twin):
    """The issue's probe: the reference policy on the 80 s profile, the encoder frozen at read 720
    (-33.5 deg) while 11.2 V drove the beam to the +60 deg end stop for 8.4 s, exit 0: a frozen
    reading makes the policy's output constant, and the stuck checks wait for the drive to vary.
    The model says no plant near it rests at -33.5 deg under 11.2 V: stopped within a second,
    the beam's blind excursion a few degrees."""
    policy, ep = _reference_policy()
    sim = twin.sim(faults=Faults(stuck_from=720), seed=0)
    rec = _Recorder(sim)
    with pytest.raises(bk.ModelDisagreement, match="frozen"):
        with Device(sim, sim.clock, SafetyConfig(), None, twin.events(), plant=ep.plant) as device:
            run_device_eval(device, ep, policy)
    frozen = [r for r in rec.rows if r[0] >= 720]
    assert len(frozen) <= 10, f"stopped {len(frozen)} periods after the freeze"
    blind = max(abs(true - seen) for _, true, seen, _ in frozen)
    assert math.degrees(blind) < 10.0, math.degrees(blind)
    assert sim.drive == 0.0 and not sim.is_open


def test_a_frozen_reading_near_the_end_stop_is_caught_as_the_drive_holds(twin):
    """A sensor frozen at 0 deg (the beam at rest) and then a steady 8 V: the fast stuck check
    fires on the drive's 3 V shift too; with it off the model check alone stops it within 6
    periods of the step, before the beam is 10 deg away."""
    sim = twin.sim(sensor_noise_std=0.0, faults=Faults(stuck_from=10))
    rec = _Recorder(sim)
    device = Device(sim, sim.clock, SafetyConfig(stuck_fast_steps=0, stuck_steps=0), None, twin.events())
    with pytest.raises(bk.ModelDisagreement):
        with device:
            for k in range(100):
                device.period(0.0 if k < 20 else 8.0)
    assert k - 20 <= 6, k
    assert math.degrees(max(abs(t - s) for _, t, s, _ in rec.rows)) < 10.0


def _model_check_hand(pitch_deg: float, volts: float, steps: int = 5, periods: int | None = None):
    """The twin-free check: ``periods`` (default ``steps`` + 1) identical readings under ``volts``
    held from rest."""
    check = ModelCheck(env_lib.make_params("baseline").plant, steps=steps)
    for _ in range(steps + 1 if periods is None else periods):
        check.update(math.radians(pitch_deg), volts)


def test_the_model_check_by_hand():
    """Hand-worked: the nominal plant holds sin(theta) = 0.150 V / 1.2268 (thrust 0.1497 rad/s^2
    per settled volt, gravity 1.2268 rad/s^2), so 5 V rests at 37.6 deg. Held there: no fault, nor
    under 11.2 V (2.2 x 5 V is within the allowed x1.5 on thrust times x1.5 on gravity); under 16 V
    or -5 V, or at 0 V far from 0: a fault within 5 periods; 0 V and 1 V at 0 deg (inside the
    allowed 1 V dead band): none."""
    theta_5v = math.degrees(math.asin(5.0 * 0.14973 / 1.22676))
    assert abs(theta_5v - 37.6) < 0.1
    _model_check_hand(theta_5v, 5.0)
    _model_check_hand(0.0, 0.0)
    _model_check_hand(0.0, 1.0)
    _model_check_hand(theta_5v, 11.2, steps=5, periods=30)
    with pytest.raises(bk.ModelDisagreement):  # the rotor's 0.15 s spin-up from rest: one more period
        _model_check_hand(theta_5v, 16.0, periods=7)
    for pitch, volts in [(theta_5v, -5.0), (-33.5, 11.2), (30.0, 0.0), (0.0, 6.0)]:
        with pytest.raises(bk.ModelDisagreement):
            _model_check_hand(pitch, volts)


def test_the_model_check_raises_no_false_alarm_on_a_unit_unlike_the_model(twin):
    """The identification's twin (thrust x0.8, Dp x1.5, Dm x1.3, Jprop x1.3) and a 1 V dead band:
    the reference policy's whole profile, no fault (its holds rest where the nominal model does
    not)."""
    policy, ep = _reference_policy()
    for mismatch, dead in [({"thrust_scale": 0.8, "Dp": 1.5, "Dm": 1.3, "Jprop": 1.3}, 0.0), ({}, 1.0)]:
        sim = SimBackend(ep.plant.replace(dead_zone=dead), twin.sim().clock,
                         twin.sim(mismatch=mismatch).config)
        with Device(sim, sim.clock, SafetyConfig(), None, twin.events(), plant=ep.plant) as device:
            ev = run_device_eval(device, ep, policy)
        assert not ev.crashed_any and ev.deviation_deg < 6.0, (mismatch, dead, ev.deviation_deg)


# --------------------------------------------------------------------------------------
# Item 4: a beam held still while the encoder is zeroed
# --------------------------------------------------------------------------------------


class _HeldSim(SimBackend):
    """The twin whose beam is held still at its start pose (``initial_theta``) for the first
    ``held_reads`` reads, then let go: the encoder was zeroed on a held beam."""

    held_reads = 7

    def _advance_to(self, t_end):
        super()._advance_to(t_end)
        if self.n_reads < self.held_reads:
            self.state = (float(self.config.initial_theta), 0.0, self.state[2])


def test_a_beam_held_at_start_up_is_caught_before_the_profile_drives_it_to_the_stop(twin):
    """Held at 30 deg for the first 7 reads (past the 5-period zero check), then released: eval
    logged one settle timeout, drove 73 periods at the +60 deg stop and exited 0. The beam then
    rests at a reading of -30 deg at 0 V, where no plant rests: a fault during the settle."""
    policy, ep = _reference_policy()
    base = twin.sim(initial_theta=math.radians(30.0))
    sim = _HeldSim(ep.plant, base.clock, base.config)
    rec = _Recorder(sim)
    with pytest.raises((bk.ModelDisagreement, bk.RecoveryLimitExceeded)):
        with Device(sim, sim.clock, SafetyConfig(), None, twin.events(), plant=ep.plant) as device:
            run_device_eval(device, ep, policy)
    assert max(abs(d) for *_, d in rec.rows) == 0.0, "nothing was driven"


def test_a_beam_held_at_start_up_ends_training_before_it_drives_the_stop(tmp_path, twin):
    """The same in train (which started its first episode where the beam was): it exited 0 after
    48 safety stops and 28 periods at the stop at up to 24 V. Now the run starts only from a beam
    at rest where it was zeroed: nothing is driven."""
    from aero_jax.hardware.train import train

    base = twin.sim(initial_theta=math.radians(30.0))
    sim = _HeldSim(twin.plant(), base.clock, base.config)
    rec = _Recorder(sim)
    with pytest.raises((bk.ModelDisagreement, bk.RecoveryLimitExceeded)):
        train(sim, sim.clock, twin.train_setup(tmp_path / "run", steps=640))
    assert max(abs(d) for *_, d in rec.rows) == 0.0, "nothing was driven"


# --------------------------------------------------------------------------------------
# Item 2: SIGHUP and SIGQUIT run the safe stop
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("signame", ["SIGHUP", "SIGQUIT"])
def test_a_hang_up_runs_the_safe_stop(signame, tmp_path):
    """A closed terminal (SIGHUP) or SIGQUIT while eval drives the twin in real time: exit -1/-3,
    no safe stop, the amplifier on, in 4 of 4 runs. Now: the stop, exit 128 + the signal."""
    import os
    import subprocess

    out = tmp_path / "ev"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "aero_jax.hardware", "eval", "--backend", "sim", "--policy",
                             str(REFERENCE), "--arm", ARM, "--out", str(out), "--log-level", "WARNING"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 90
    while proc.poll() is None and time.monotonic() < deadline:
        if (out / "events.jsonl").is_file() and any(e["event"] == "opened" for e in read_events(out / "events.jsonl")):
            break
        time.sleep(0.05)
    time.sleep(0.5)
    assert proc.poll() is None, proc.communicate()[1][-2000:]
    sig = getattr(signal, signame)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, (proc.returncode, stderr[-2000:])
    events = read_events(out / "events.jsonl")
    names = [e["event"] for e in events]
    assert "safe_stop" in names and names[-1] == "stopped", names[-6:]
    assert [e["step"] for e in events if e["event"] == "shutdown"] == ["0 V written", "amplifier disabled",
                                                                        "device closed"]
    assert "Traceback" not in stderr, stderr[-2000:]


def test_every_catchable_ending_signal_is_held_during_the_stop():
    from aero_jax.hardware import safety
    from aero_jax.hardware.cli import ENDING_SIGNALS

    for name in ("SIGTERM", "SIGHUP", "SIGQUIT"):
        assert getattr(signal, name) in ENDING_SIGNALS
        assert getattr(signal, name) in safety._HELD_SIGNALS
    assert np.isin([signal.SIGINT], safety._HELD_SIGNALS).all()


# --------------------------------------------------------------------------------------
# Item 8: a fallback resume keeps only the rows it continues; a torn last row
# --------------------------------------------------------------------------------------


def _train_steps(out) -> list[int]:
    import csv

    with open(out / "transitions.csv", newline="") as fh:
        return [int(r["step"]) for r in csv.DictReader(fh) if r["phase"] == "train"]


def _tiny_train(out, *extra):
    return main(["train", *SIM, "--steps", "64", "--n-steps", "64", "--batch-size", "32", "--n-epochs", "1",
                 "--eval-freq", "100000", "--out", str(out), *extra])


def test_a_fallback_resume_sets_aside_the_rows_of_the_abandoned_rollout(tmp_path):
    """The newest checkpoint damaged, ``--resume --fallback`` continues from the one before it, but
    kept the rows of the rollout it abandoned (384 rows for 320 steps). Now every training step
    is in ``transitions.csv`` once, the abandoned ones in ``transitions.abandoned.csv``."""
    out = tmp_path / "run"
    assert _tiny_train(out, "--steps", "128") == 0
    assert _train_steps(out) == list(range(1, 129))
    newest = sorted((out / "checkpoints").glob("step_*"))[-1]
    victim = max((p for p in newest.rglob("*") if p.is_file() and p.name != "checksums.json"),
                 key=lambda p: p.stat().st_size)
    raw = bytearray(victim.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    victim.write_bytes(bytes(raw))
    assert _tiny_train(out, "--steps", "192", "--resume", "--fallback") == 0
    assert _train_steps(out) == list(range(1, 193))
    aside = (out / "transitions.abandoned.csv").read_text().splitlines()
    assert sum(1 for ln in aside[1:] if ln.startswith("train,")) == 64


def test_a_torn_last_row_is_set_aside_before_the_log_is_appended_to(tmp_path):
    """A kill mid-row (a full disk) leaves half a line; the next session appended its first row to
    it (one garbled row). Now the torn row moves to ``transitions.abandoned.csv``, completed."""
    from aero_jax.hardware.logs import TRANSITION_COLUMNS, TransitionLog

    path = tmp_path / "transitions.csv"
    header = ",".join(TRANSITION_COLUMNS)
    path.write_text(header + "\n" + "train,0,1,0,0.1,0.0,0.0,0.1,1.0,-1,0,0,0,-5,1\n" + "train,0,2,1,0.2,0.0")
    log = TransitionLog(path)
    log.write(phase="settle", step=0, pitch_rad=0.0)
    log.close()
    lines = path.read_text().splitlines()
    assert lines[0] == header and len(lines) == 3
    assert all(len(ln.split(",")) == len(TRANSITION_COLUMNS) for ln in lines)
    assert (tmp_path / "transitions.abandoned.csv").read_text().splitlines()[1] == "train,0,2,1,0.2,0.0"
