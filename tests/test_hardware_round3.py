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
from aero_jax.hardware.policy_np import NumpyPolicy
from aero_jax.hardware.safety import SafetyConfig
from aero_jax.hardware.sim import Faults, SimBackend
from aero_jax.learner import policy_files
from aero_jax.task import env as env_lib

REPO = Path(__file__).resolve().parent.parent
REFERENCE = REPO / "results" / "reference" / "ablations"
ARM = "new_setting+action_penalty"
QUIET = ["--log-level", "ERROR"]
SIM = ["--backend", "sim", "--no-realtime", *QUIET]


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
    from aero_jax.hardware.model_check import ModelCheck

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
        sim = SimBackend(ep.plant.replace(dead_zone=dead), twin.sim().clock, twin.sim(mismatch=mismatch).config)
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
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "aero_jax.hardware",
            "eval",
            "--backend",
            "sim",
            "--policy",
            str(REFERENCE),
            "--arm",
            ARM,
            "--out",
            str(out),
            "--log-level",
            "WARNING",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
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
    assert [e["step"] for e in events if e["event"] == "shutdown"] == [
        "0 V written",
        "amplifier disabled",
        "device closed",
    ]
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


def test_a_fallback_resume_sets_aside_the_rows_of_the_abandoned_rollout(tmp_path, tiny_train, damage_newest_checkpoint):
    """The newest checkpoint damaged, ``--resume --fallback`` continues from the one before it, but
    kept the rows of the rollout it abandoned (384 rows for 320 steps). Now every training step
    is in ``transitions.csv`` once, the abandoned ones in ``transitions.abandoned.csv``."""
    out = tmp_path / "run"
    assert tiny_train(out, *QUIET, "--steps", "128") == 0
    assert _train_steps(out) == list(range(1, 129))
    damage_newest_checkpoint(out)
    assert tiny_train(out, *QUIET, "--steps", "192", "--resume", "--fallback") == 0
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


# --------------------------------------------------------------------------------------
# Item 5: a resume with other safety or twin settings, an edited run.json
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "flags",
    [
        ["--max-voltage", "12"],
        ["--safety-pitch-deg", "50"],
        ["--safety-stop", "truncate"],
        ["--stop-cap", "50"],
        ["--mismatch", "Jp=1.1"],
        ["--latency-s", "0.1"],
    ],
)
def test_a_resume_with_other_device_settings_is_refused(flags, tmp_path, capsys, tiny_train):
    """``train --resume`` used the changed option while ``run.json`` still recorded the old one."""
    out = tmp_path / "run"
    assert tiny_train(out, *QUIET) == 0
    before = (out / "transitions.csv").read_bytes()
    capsys.readouterr()
    assert tiny_train(out, *QUIET, "--steps", "128", "--resume", *flags) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flags[0] in err[0] and "run.json" in err[0], err
    assert (out / "transitions.csv").read_bytes() == before, "nothing written"


def test_an_edited_run_json_is_refused(tmp_path, capsys, tiny_train):
    import json

    out = tmp_path / "run"
    assert tiny_train(out, *QUIET) == 0
    run = json.loads((out / "run.json").read_text())
    run["config"]["learning_rate"] = 0.1
    (out / "run.json").write_text(json.dumps(run))
    capsys.readouterr()
    assert tiny_train(out, *QUIET, "--steps", "128", "--resume") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "run.json" in err[0] and "edited" in err[0], err


# --------------------------------------------------------------------------------------
# Item 6: --fault overrun, a repeated --fault, check --fault logfail
# --------------------------------------------------------------------------------------


def test_the_overrun_fault_exceeds_the_overrun_limit(twin):
    """10 stalls against a limit of 10 never raised; now every read stalls from READ on."""
    from aero_jax.hardware.sim import parse_faults

    sim = twin.sim(faults=parse_faults(["overrun@12"]))
    with pytest.raises(bk.OverrunLimitExceeded):
        with Device(sim, sim.clock, SafetyConfig(max_overruns=10), None, twin.events()) as device:
            for _ in range(60):
                device.period(0.0)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["eval", "--fault", "drop@5", "--fault", "drop@30"], "--fault drop@30"),
        (["eval", "--fault", "overrun", "--fault", "watchdog@40"], "--fault watchdog@40"),
        (["check", "--fault", "logfail@3"], "logfail"),
    ],
)
def test_faults_that_would_do_nothing_are_refused(argv, needle, tmp_path, capsys):
    extra = ["--policy", str(REFERENCE), "--arm", ARM, "--out", str(tmp_path / "o")] if argv[0] == "eval" else []
    assert main([*argv, *SIM, *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------------------
# Item 7: one process per output directory and per board
# --------------------------------------------------------------------------------------


def test_a_second_command_on_a_locked_out_is_refused(tmp_path, capsys, tiny_train):
    """Two ``train --out D`` 2 s apart both exited 0 and mixed their rows and checkpoints."""
    from aero_jax.hardware import locks

    out = tmp_path / "run"
    with locks.hold(out, {"name": "sim"}):
        assert tiny_train(out, *QUIET) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "in use by pid" in err[0], err
        assert not (out / "transitions.csv").exists()
    assert not (out / ".lock").exists()
    assert tiny_train(out, *QUIET) == 0


def test_the_board_is_locked_across_output_directories(tmp_path):
    from aero_jax.hardware import locks

    info = {"name": "quanser", "board_id": f"test{time.time_ns()}"}
    with locks.hold(tmp_path / "a", info):
        with pytest.raises(locks.LockedError, match="board"):
            with locks.hold(tmp_path / "b", info):
                pass
    with locks.hold(tmp_path / "b", info):
        pass


# --------------------------------------------------------------------------------------
# Items 9 and 10: tracebacks and misleading messages
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["train", "--n-epochs", "1000000000000"], "--n-epochs"),
        (["train", "--n-steps", "100000000000"], "--n-steps"),
        (["train", "--train-seed", "-1"], "--train-seed"),
        (["train", "--sim-seed", "-1"], "--sim-seed"),
        (["excite", "--excite-seed", "-1"], "--excite-seed"),
        (["excite", "--prbs-v", "30"], "[0, 12]"),  # the options said (0, 24], the plan [0, 12]
        (["train", "--stop-cap", "0.5"], "[1, inf]"),
    ],
)
def test_bad_numbers_are_refused_before_the_device_opens(argv, needle, tmp_path, capsys):
    out = tmp_path / "o"
    tail = ["--steps", "64"] if argv[0] == "train" else []
    assert main([*argv, *SIM, *tail, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not out.exists()


def test_zero_means_off_where_the_help_says_so(tmp_path):
    from aero_jax.hardware.cli import build_parser
    from aero_jax.hardware.options import validate_args

    args = build_parser().parse_args(
        [
            "train",
            *SIM,
            "--steps",
            "64",
            "--out",
            str(tmp_path / "o"),
            "--call-timeout-s",
            "0",
            "--stuck-steps",
            "0",
            "--stop-cap",
            "inf",
        ]
    )
    validate_args(args)  # accepted


def test_a_read_only_or_dangling_out_is_bad_input(tmp_path, capsys):
    import os

    if os.geteuid() == 0:
        ro_ok = False  # root writes anywhere: only the dangling link is tested
    else:
        ro_ok = True
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
    link = tmp_path / "dangling"
    link.symlink_to(tmp_path / "nowhere")
    for out in [link] + ([ro] if ro_ok else []):
        assert main(["eval", *SIM, "--policy", str(REFERENCE), "--arm", ARM, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--out" in err[0], err


def test_a_failed_open_says_nothing_was_driven(monkeypatch, capsys):
    """An unplugged board (the HIL's ``open`` fails) reported exit 4 "the drive may still be on"."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_hardware_quanser import HILError, _fake_sdk, make_fake_hil

    hil = make_fake_hil(counts=(0,))

    def refuse(self, board_type, board_id):
        raise HILError("-1010: no such board")

    hil.HIL.open = refuse
    _fake_sdk(monkeypatch, hil)
    code = main(["check", "--backend", "quanser", "--log-level", "CRITICAL"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "nothing was driven" in err[0] and "may still be on" not in err[0], err


def test_an_error_of_the_hil_constructor_is_one_line(monkeypatch, capsys):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_hardware_quanser import HILError, _fake_sdk, make_fake_hil

    hil = make_fake_hil(counts=(0,))

    def no_driver(self):
        raise HILError("-1003: the driver is not installed")

    hil.HIL.__init__ = no_driver
    _fake_sdk(monkeypatch, hil)
    code = main(["check", "--backend", "quanser", "--log-level", "CRITICAL"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "HIL()" in err[0], err


# --------------------------------------------------------------------------------------
# Item 11: a sensor frozen past the safety limit in train; JAX with the amplifier on
# --------------------------------------------------------------------------------------


def test_a_sensor_frozen_past_the_safety_limit_in_train_is_named_at_once(tmp_path, twin):
    """Frozen at a reading past 55 deg: the run sat 120 s at 0 V and blamed "a wrong zero". At 0 V
    no plant rests at 56 deg: the model check names the frozen sensor within a second."""
    from aero_jax.hardware.sim import SimBackend, SimConfig
    from aero_jax.hardware.train import train

    class FrozenHigh(SimBackend):
        def read(self):
            r = super().read()
            if self.n_reads > 40:
                return bk.Reading(pitch=math.radians(56.0), stamp=r.stamp, counts=None)
            return r

    sim = FrozenHigh(twin.plant(), twin.sim().clock, SimConfig(seed=2, quantize=False, sensor_noise_std=0.0))
    t0 = None
    with pytest.raises(bk.ModelDisagreement, match="frozen"):
        train(sim, sim.clock, twin.train_setup(tmp_path / "run", steps=640, safety=SafetyConfig(max_pitch_rate=0.0)))
    t0 = sim.n_reads
    assert t0 - 41 <= 12, f"{t0 - 41} periods after the freeze"


def test_no_jax_work_runs_with_the_amplifier_on_in_the_first_rollout(tmp_path, twin, monkeypatch):
    """The first training period came up to 0.96 s after the start-up hold with the amplifier on
    (the host formulation built with ``jnp.asarray`` in the loop): on a loaded host, past the
    0.5 s watchdog. Here a JAX array built while the twin's amplifier is on is recorded."""
    import jax.numpy as jnp

    from aero_jax.hardware.train import train

    sim = twin.sim()
    seen = []
    real = jnp.asarray

    def asarray(*a, **k):
        if sim.amp_enabled:
            seen.append(sim.n_reads)
        return real(*a, **k)

    monkeypatch.setattr(jnp, "asarray", asarray)
    train(sim, sim.clock, twin.train_setup(tmp_path / "run", steps=64))
    assert seen == [], f"JAX calls at reads {seen[:5]} with the amplifier on"


# --------------------------------------------------------------------------------------
# Issue 35 item 7 (parts): the help, a relative --policy, identify on the committed log
# --------------------------------------------------------------------------------------


def test_the_overview_help_shows_every_subcommands_usage(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for command in ("eval", "train", "check", "excite"):
        assert f"python -m aero_jax.hardware {command} [-h] --backend {{sim,quanser}}" in out, command


def test_a_committed_reference_is_found_from_another_directory(tmp_path, monkeypatch):
    from aero_jax.hardware.cli import build_parser
    from aero_jax.hardware.options import UsageError, validate_args

    monkeypatch.chdir(tmp_path)
    args = build_parser().parse_args(["eval", *SIM, "--policy", "results/reference/ablations", "--arm", ARM])
    validate_args(args)
    assert Path(args.policy) == REFERENCE
    args = build_parser().parse_args(["eval", *SIM, "--policy", "results/reference/nothing"])
    with pytest.raises(UsageError, match="nor in the aero_jax checkout"):
        validate_args(args)


def test_identify_on_the_committed_excitation_plan_says_how_to_record_its_log(capsys):
    from aero_jax.identify.cli import main as identify

    committed = REPO / "results" / "reference" / "identification" / "excite_log"
    if (committed / "transitions.csv").is_file():
        pytest.skip("a regenerated log is present")
    assert identify([str(committed), "--out", "/nonexistent/x.toml"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "excite --backend sim --no-realtime" in err[0], err
