"""Issue 38's residue, the device side's fourth round: the model check on a beam braked hard while
it climbs (a false alarm that stopped the committed twin run), a freeze in the profile's last hold,
and the further probes (a reading off by an offset, a sign flip, a scaled or delayed encoder, a
clock that jumps, a write that clamps).

Each fault is injected into the twin; each test fails on the code before its fix.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from aero_jax.hardware import backend as bk
from aero_jax.hardware.model_check import ModelCheck
from aero_jax.task import env as env_lib

ARM = "new_setting+action_penalty"

# The nominal twin's training run (``train --backend sim --no-realtime --steps 250000``, seed 0):
# (pitch reading [rad], voltage applied over the period that ended at it [V]) from the 10th period
# of the settle before its 12th episode to the read that raised (its voltage as the message gave it).
# The beam climbs at 11 deg/s into -24 V and -13.4 V and stops within one count: braked, not frozen.
_BRAKED_CLIMB = [
    (-0.7657632, 0.0), (-0.69595, 0.0), (-0.6261369, 0.0), (-0.5475971, 0.0), (-0.4646939, 0.0),
    (-0.3796091, 0.0), (-0.2945243, 0.0), (-0.2094395, 0.0), (-0.122173, 0.0), (-0.03708825, 0.0),
    (0.04581489, 0.0), (0.1243547, 8.873748), (0.2028945, -15.22604), (0.270526, -24.0),
    (0.3207043, 5.212746), (0.3490659, 2.488545), (0.3687008, -22.51116), (0.3752458, 12.49684),
    (0.3708825, 3.100158), (0.3621558, -13.38983), (0.3468842, 17.37909), (0.3316126, -0.9558383),
    (0.3163409, -10.39796), (0.296706, 19.42179), (0.2792527, 2.466393), (0.270526, 18.4152),
    (0.2683444, 4.904751), (0.2814343, -10.12653), (0.290161, -1.51004), (0.2923426, 1.15984),
    (0.2945243, 24.0), (0.3010693, -12.31605), (0.3119776, -10.09917), (0.3097959, 1.574788),
    (0.3054326, 24.0), (0.3076143, 20.67562), (0.3250676, -2.127978), (0.3556108, 7.864373),
    (0.3839724, -24.0), (0.4036074, -13.41167), (0.4057891, 24.0), (0.4057891, 15.5),
]  # fmt: skip


def _plant():
    return env_lib.make_params(ARM).plant


def test_a_beam_braked_hard_while_it_climbs_is_not_a_frozen_sensor():
    """The committed twin run could not be regenerated: at its 530th training step the stop-dead
    test raised "stopped dead at 23.25 deg right after moving at 11 deg/s, under 15.5 V" on the
    nominal twin. The 11 deg/s is the mean over the period before the stop, the speed at its
    middle; the half period after it, under -13.4 V with the rotors still at -24 V's speed, braked
    the beam (about 1.7 rad/s^2). Replayed, no fault."""
    check = ModelCheck(_plant())
    for pitch, volts in _BRAKED_CLIMB:
        check.update(pitch, volts)


def test_the_stop_dead_test_still_sees_a_reading_frozen_in_a_fast_climb():
    """The same climb at 11 deg/s, but under a drive that pushes it on (+12 V throughout): no plant
    stops within one count in two periods; raised at the third identical reading."""
    check = ModelCheck(_plant())
    for _ in range(5):
        check.update(0.0, 0.0)
    pitch = 0.0
    for _ in range(6):
        pitch += math.radians(1.1)
        check.update(pitch, 12.0)
    with pytest.raises(bk.ModelDisagreement, match="stopped dead"):
        for _ in range(3):
            check.update(pitch, 12.0)


# --------------------------------------------------------------------------------------
# A reading that jumps within one period: an offset, a sign flip, a noise burst
# --------------------------------------------------------------------------------------


def _hold_then(twin, faults, volts: float = 3.0, periods: int = 80, **safety):
    """The twin (no noise) held at ``volts`` from read 20 on (0 V before); returns the read that
    raised and the twin. The beam swings up to about 21 deg and rests there."""
    from aero_jax.hardware.host_env import Device
    from aero_jax.hardware.safety import SafetyConfig

    sim = twin.sim(sensor_noise_std=0.0, faults=faults)
    device = Device(sim, sim.clock, SafetyConfig(**safety), None, twin.events())
    with pytest.raises(bk.ImplausibleReading) as err:
        with device:
            for k in range(periods):
                device.period(0.0 if k < 20 else volts)
    return sim.n_reads - 1, sim, str(err.value)


@pytest.mark.parametrize("fault", ["jump", "flip"])
def test_a_reading_that_jumps_within_one_period_is_implausible(twin, fault):
    """A 10 deg offset that appears within one period (1.75 rad/s, under the rate check's 6 rad/s)
    passed every check: the reference policy held the beam 10 deg off its targets for the rest of
    the profile, exit 0, its deviation 5.07 deg instead of 3.60. A sign flip at a hold of 7 deg
    (1 V) the same (a 14 deg jump, 2.4 rad/s). No plant changes its speed by 100 deg/s within a
    period under 1-3 V (the model's bound is about 20 deg/s): raised at the read that jumped."""
    from aero_jax.hardware.sim import Faults

    at = 60
    faults = Faults(jump_at=at) if fault == "jump" else Faults(flip_at=at)
    read, sim, message = _hold_then(twin, faults, volts=3.0 if fault == "jump" else 1.0)
    assert read == at, read
    assert "jumped" in message and sim.drive == 0.0 and not sim.is_open


def test_the_jump_test_leaves_a_beam_struck_by_full_drive_alone(twin):
    """No false alarm: +-24 V reversing every 1.2 s, the beam slammed from end stop to end stop
    (readings up to 60.1 deg, 3.2 rad/s between two readings), and 10 s at 0 V between bouts, with
    the twin's noise and latency, for 60 s; then the twin's thrust x0.6 and Jprop x1.3 (a rotor
    30 % slower than the model's)."""
    from aero_jax.hardware.host_env import Device
    from aero_jax.hardware.safety import SafetyConfig

    for mismatch in ({}, {"thrust_scale": 0.6, "Jprop": 1.3}):
        sim = twin.sim(mismatch=mismatch)
        device = Device(sim, sim.clock, SafetyConfig(pitch_limit=math.radians(89.0)), None, twin.events())
        with device:
            for k in range(600):
                device.period(0.0 if k < 20 or (k // 100) % 2 else (24.0 if (k // 12) % 2 else -24.0))


def test_rehearse_a_jump_on_the_command_line(tmp_path, capsys):
    """``eval --fault jump@300``: one line naming the jump, exit 1 (stopped safely by a fault)."""
    from aero_jax.hardware.cli import main

    out = tmp_path / "ev"
    args = ["eval", "--backend", "sim", "--no-realtime", "--log-level", "ERROR", "--out", str(out)]
    code = main(args + ["--policy", "results/reference/ablations", "--arm", ARM, "--seed", "0", "--fault", "jump@300"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "ImplausibleReading" in err[0] and "jumped" in err[0], err
    assert not (out / "eval_metrics.json").exists()


# --------------------------------------------------------------------------------------
# A freeze at a target step, and one during a hold under identified bounds
# --------------------------------------------------------------------------------------


def _stuck_profile(twin, at: int, **safety):
    """The reference policy's profile on the nominal twin, the encoder frozen from read ``at``;
    ``(rows, error)`` with rows ``(read, true pitch, reading, drive)``."""
    from aero_jax.hardware.device_eval import run_device_eval
    from aero_jax.hardware.host_env import Device
    from aero_jax.hardware.policy_np import NumpyPolicy
    from aero_jax.hardware.safety import SafetyConfig
    from aero_jax.hardware.sim import Faults
    from aero_jax.learner import policy_files

    reference = Path(__file__).resolve().parent.parent / "results" / "reference" / "ablations"
    lp = policy_files.load_policy(reference, ARM, 0)
    spec = policy_files.read_policies_index(reference)["specs"][ARM]
    ep = env_lib.make_params(spec["preset"], **spec.get("overrides", {}))
    sim = twin.sim(seed=0, faults=Faults(stuck_from=at))
    rows, inner = [], sim.read

    def read():
        r = inner()
        rows.append((sim.n_reads - 1, sim.state[0] - sim._zero, r.pitch, sim.drive))
        return r

    sim.read = read
    with pytest.raises(bk.HardwareFault) as err:
        with Device(sim, sim.clock, SafetyConfig(**safety), None, twin.events(), plant=ep.plant) as device:
            run_device_eval(device, ep, NumpyPolicy(lp.params), require_settled=True)
    return rows, err.value


def test_a_reading_frozen_at_a_target_step_is_stopped_at_the_next_read(twin):
    """``stuck@620``: frozen as the beam swung off to the 40 deg step's target, stopped dead two
    periods later, the beam 14.1 deg from the reading by then. The jump test sees the speed drop
    to nothing within one period, faster than any plant brakes: stopped at the next read, the beam
    under 7 deg away."""
    rows, err = _stuck_profile(twin, 620)
    assert isinstance(err, bk.ModelDisagreement) and "frozen" in str(err), err
    assert rows[-1][0] - 620 <= 1, rows[-1][0]
    blind = max(abs(t - s) for k, t, s, _ in rows if k >= 620)
    assert math.degrees(blind) < 7.0, math.degrees(blind)


def test_identified_bounds_stop_a_freeze_in_the_first_hold_within_a_period_of_the_motion(twin):
    """The claim of docs/hardware.md for ``--model-check-factor 1.1 --model-check-volts 0.25`` with
    the plant known (the nominal twin against the nominal model): ``stuck@100``, frozen in the
    first hold near 0 deg, is seen once the 5 deg step moves the beam: within 3 periods of its
    first degree of blind motion, the blind error under 3 deg (the defaults, which allow a 1 V dead
    band: 1.9 s and 24 deg)."""
    rows, err = _stuck_profile(twin, 100, model_check_factor=1.1, model_check_volts=0.25)
    assert isinstance(err, bk.ModelDisagreement), err
    moved = next(k for k, t, s, _ in rows if k >= 100 and abs(t - s) > math.radians(1.0))
    assert rows[-1][0] - moved <= 3, (moved, rows[-1][0])
    assert math.degrees(max(abs(t - s) for k, t, s, _ in rows if k >= 100)) < 3.0
