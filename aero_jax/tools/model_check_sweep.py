"""``python -m aero_jax.tools.model_check_sweep``: the device side's sensor checks measured on the twin.

    python -m aero_jax.tools.model_check_sweep stuck                        # --fault stuck@K, K = 20..800
    python -m aero_jax.tools.model_check_sweep stuck --factor 1.1 --volts 0.25 --twin identified
    python -m aero_jax.tools.model_check_sweep alarms --seeds 0 1 2         # 15 arms x 3 seeds x 7 twins

``stuck``: the reference policy (``results/reference/ablations``, ``new_setting+action_penalty``
seed 0) on the 80 s profile, as ``python -m aero_jax.hardware eval --backend sim --no-realtime``
runs it (the same :class:`~aero_jax.hardware.host_env.Device` and
:func:`~aero_jax.hardware.device_eval.run_device_eval`, in this process), with the encoder frozen
from read K on; per run: stopped or not, the seconds from the freeze to the stop, the largest
blind error (the beam's true pitch against the frozen reading) and the seconds from the beam's
first degree of blind motion to the stop. ``--twin identified``: the identification's twin
(thrust x0.8, Dp x1.5, Dm x1.3, Jprop x1.3) checked against the plant the identification fitted
on it (``results/reference/identification/identified_plant.toml``), as ``--plant`` would give it.

``alarms``: every reference arm's policies with no fault on seven twins (nominal; the
identification's; a 1 V and a 2 V dead band; thrust x0.6; Dm x1.6; pitch friction 0.002 N m),
the model checked against the nominal plant; prints every run that a check stopped (a false
alarm). With ``--factor``/``--volts`` the nominal and the identification's twins only, each
against its own plant (nominal, identified): tight bounds assume a model identified on the unit.

Both print one line per run and a summary line (JSON), and write nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import tomllib
from pathlib import Path

import numpy as np

from aero_jax.hardware import backend as bk
from aero_jax.hardware.device_eval import run_device_eval
from aero_jax.hardware.host_env import Device
from aero_jax.hardware.policy_np import NumpyPolicy
from aero_jax.hardware.realtime import FakeClock
from aero_jax.hardware.safety import SafetyConfig
from aero_jax.hardware.sim import Faults, SimBackend, SimConfig
from aero_jax.learner import policy_files
from aero_jax.task import env as env_lib

CHECKOUT = Path(__file__).resolve().parents[2]
REFERENCE = CHECKOUT / "results" / "reference" / "ablations"
IDENTIFIED = CHECKOUT / "results" / "reference" / "identification" / "identified_plant.toml"
ARM = "new_setting+action_penalty"
IDENT_MISMATCH = {"thrust_scale": 0.8, "Dp": 1.5, "Dm": 1.3, "Jprop": 1.3}
TWINS = {
    "nominal": {},
    "identified": {"mismatch": IDENT_MISMATCH},
    "dead_band_1V": {"plant": {"dead_zone": 1.0}},
    "dead_band_2V": {"plant": {"dead_zone": 2.0}},
    "thrust_x0.6": {"mismatch": {"thrust_scale": 0.6}},
    "Dm_x1.6": {"mismatch": {"Dm": 1.6}},
    "friction_0.002Nm": {"plant": {"pitch_friction": 0.002}},
}
"""The twins: ``mismatch`` (factors on the twin's plant) or ``plant`` (fields the twin has and
the model does not)."""


def _policy(arm: str, seed: int):
    lp = policy_files.load_policy(REFERENCE, arm, seed)
    spec = policy_files.read_policies_index(REFERENCE)["specs"][arm]
    return NumpyPolicy(lp.params), env_lib.make_params(spec["preset"], **spec.get("overrides", {}))


def _identified(plant):
    with open(IDENTIFIED, "rb") as fh:
        return plant.replace(**tomllib.load(fh)["plant"])


def _run_one(arm: str, seed: int, twin: str, safety: SafetyConfig, faults=None, model=None):
    """One profile on ``twin``; ``(rows, error)``: per read ``(read, true pitch, reading, drive)``
    [rad, V] and the fault that stopped it (None: the profile ran to its end). ``model``: the
    plant the checks use (default the arm's nominal one)."""
    policy, ep = _policy(arm, seed)
    tw = TWINS[twin]
    clock = FakeClock()
    sim = SimBackend(
        ep.plant.replace(**tw.get("plant", {})),
        clock,
        SimConfig(seed=0, mismatch=tw.get("mismatch", {}), faults=faults or Faults()),
    )
    rows, inner = [], sim.read

    def read():  # what the beam did and what the host saw, every read
        r = inner()
        rows.append((sim.n_reads - 1, sim.state[0] - sim._zero, r.pitch, sim.drive))
        return r

    sim.read = read
    try:
        with Device(sim, clock, safety, None, lambda *a, **k: None, plant=model or ep.plant) as device:
            run_device_eval(device, ep, policy, require_settled=True)
    except bk.HardwareFault as err:
        return rows, err
    return rows, None


def stuck(args) -> dict:
    safety = SafetyConfig(model_check_factor=args.factor, model_check_volts=args.volts)
    _, ep = _policy(ARM, 0)
    model = _identified(ep.plant) if args.twin == "identified" else None
    runs = []
    for k in range(20, 801, 20):
        rows, err = _run_one(ARM, 0, args.twin, safety, Faults(stuck_from=k), model)
        frozen = [r for r in rows if r[0] >= k]
        moved = next((r[0] for r in frozen if abs(r[1] - r[2]) > math.radians(1.0)), None)
        last = rows[-1][0]
        run = {
            "K": k,
            "stopped_by": type(err).__name__ if err else None,
            "freeze_to_stop_s": round((last - k) * 0.1, 1) if err else None,
            "blind_deg": round(math.degrees(max((abs(t - s) for _, t, s, _ in frozen), default=0.0)), 1),
            "moving_to_stop_s": round((last - moved) * 0.1, 1) if err and moved is not None else None,
        }
        print(json.dumps(run), flush=True)
        runs.append(run)
    stops = [r["freeze_to_stop_s"] for r in runs if r["stopped_by"]]
    return {
        "stopped": f"{len(stops)} of {len(runs)}",
        "freeze_to_stop_s_median": float(np.median(stops)) if stops else None,
        "freeze_to_stop_s_max": max(stops, default=None),
        "blind_over_10_deg": sum(r["blind_deg"] > 10 for r in runs),
        "blind_deg_max": max(r["blind_deg"] for r in runs),
        "not_stopped": [r["K"] for r in runs if not r["stopped_by"]],
    }


def alarms(args) -> dict:
    tight = args.factor != SafetyConfig.model_check_factor or args.volts != SafetyConfig.model_check_volts
    safety = SafetyConfig(model_check_factor=args.factor, model_check_volts=args.volts)
    twins = ["nominal", "identified"] if tight else list(TWINS)
    arms = list(policy_files.read_policies_index(REFERENCE)["specs"])
    n, stopped = 0, []
    for twin in twins:
        for arm in arms:
            for seed in args.seeds:
                _, ep = _policy(arm, seed)
                model = _identified(ep.plant) if tight and twin == "identified" else None
                _, err = _run_one(arm, seed, twin, safety, model=model)
                n += 1
                if err is not None:
                    stopped.append({"twin": twin, "arm": arm, "seed": seed, "error": f"{type(err).__name__}: {err}"})
                    print(json.dumps(stopped[-1]), flush=True)
    return {"profiles": n, "stopped": len(stopped), "twins": twins, "factor": args.factor, "volts": args.volts}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.tools.model_check_sweep", description=__doc__.split("\n")[0])
    p.add_argument("what", choices=("stuck", "alarms"))
    p.add_argument("--factor", type=float, default=SafetyConfig.model_check_factor, help="--model-check-factor")
    p.add_argument("--volts", type=float, default=SafetyConfig.model_check_volts, help="--model-check-volts")
    p.add_argument("--twin", choices=("nominal", "identified"), default="nominal", help="stuck: the twin")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="alarms: the policy seeds")
    args = p.parse_args(argv)
    print(json.dumps(stuck(args) if args.what == "stuck" else alarms(args)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
