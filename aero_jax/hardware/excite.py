"""The excitation experiment: data from which ``python -m aero_jax.identify`` fits the plant.

    python -m aero_jax.hardware excite --backend sim|quanser --out DIR [--seconds N] [--max-voltage V]

The run is a sequence of segments, one per operating point of the evaluation profile's range
(``ExciteConfig.ops_deg``: 0, +-8 .. +-35 deg; the excitation and the free swings
cover the profile's +-40 deg). Each segment ``segment_s`` long:

1. a smooth (cosine) reference ramp over ``ramp_s`` from where the beam is to the point;
2. the point held with a weak PID loop around the nominal feed-forward voltage
   (:func:`aero_jax.task.plant.steady_state_voltage`) plus a random binary signal of
   ``+-prbs_v`` volts held 1..4 periods (it excites 0.1-5 Hz: the pitch resonance near
   0.2 Hz, the rotor lag near 1 Hz), with two reference steps of ``step_deg`` towards 0;
3. a *release* for the last ``release_s``: exactly 0 V, the beam swings freely from the point
   (the free decay sets gravity's torque and the damping);
4. then :meth:`Device.settle`: 0 V until the beam rests near 0 deg.

Why closed loop: a lightly damped pendulum (damping ratio ~0.16) driven open loop by steps
and noise walks into the end stop; the PID term keeps it near each point even when the unit
differs from the nominal model by tens of percent, and the log holds the voltage actually
applied, so identification does not need to know the controller. Safety: the excitation
term is dropped beyond ``soft_limit_deg``; at the safety pitch limit the motors get 0 V
(:meth:`Device.stop_motors`), the segment is abandoned (``segment_aborted``) and the beam
settles; every exit runs :class:`Device`'s safe stop (0 V, amplifier off).

Output directory: ``excite.json`` (the plan and, per session, the backend and safety
settings: the identification reads the twin's latency from here), ``transitions.csv`` (one row
per period: ``phase`` excite/settle/hold/stop, ``iteration`` = segment, ``step`` = period in
the segment, ``target_rad`` = the reference, ``action`` = the random excitation term [V],
``voltage_v`` = what was written after the clamp) and ``events.jsonl`` (``segment_start``,
``segment_done``, ``segment_aborted``, the Device's start-up and stop sequence).

Restart: running the same command again on the same ``--out`` appends a new session to both
logs and continues with the first segment without a ``segment_done``/``segment_aborted``
event; nothing logged before is touched (a segment cut by a crash keeps its rows: they are
measured data like any other). A different plan on an existing directory is refused.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from aero_jax.hardware import locks, options
from aero_jax.hardware.host_env import Device
from aero_jax.hardware.logs import EventLog, TransitionLog, close_quietly
from aero_jax.store.files import atomic_write_json
from aero_jax.task import env as env_lib
from aero_jax.task.plant import steady_state_voltage

PLAN_FILE = "excite.json"
DEFAULT_OPS_DEG = (0.0, 15.0, -15.0, 35.0, -35.0, 8.0, -25.0, 25.0, -8.0)


@dataclasses.dataclass(frozen=True)
class ExciteConfig:
    """The plan of an excitation run (angles in deg, times in s, voltages in V)."""

    seconds: float = 180.0
    """Total excitation time, settling not counted [s]; rounded to whole segments."""
    segment_s: float = 20.0
    """Length of one segment (ramp, hold with excitation, release) [s]."""
    ops_deg: tuple = DEFAULT_OPS_DEG
    """Operating points, used in turn [deg]."""
    prbs_v: float = 1.5
    """Amplitude of the random binary excitation [V]."""
    step_deg: float = 8.0
    """Size of the two reference steps inside each hold [deg], towards 0."""
    ramp_s: float = 6.0
    release_s: float = 4.0
    kp: float = 10.0
    """PD proportional gain [V/rad]."""
    kd: float = 5.0
    """PD derivative gain [V s/rad] (on the per-period difference of the pitch)."""
    ki: float = 4.0
    """Integral gain [V/(rad s)]: a unit far from the nominal model still reaches each point."""
    i_max: float = 4.0
    """Bound of the integral term [V] (anti-windup)."""
    soft_limit_deg: float = 42.0
    """Beyond this |pitch| the excitation term is dropped (the PID loop pulls back) [deg]."""
    seed: int = 0

    @property
    def n_segments(self) -> int:
        return max(1, int(round(self.seconds / self.segment_s)))

    def validate(self) -> None:
        """``ValueError`` naming the first bad value."""
        if not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"--seconds must be a positive duration, got {self.seconds}")
        if not self.segment_s >= self.ramp_s + self.release_s + 4.0:
            raise ValueError(
                f"--segment-s {self.segment_s}: must be >= ramp + release + 4 s "
                f"({self.ramp_s + self.release_s + 4.0:g} s)"
            )
        if not (0.0 <= self.prbs_v <= options.PRBS_MAX_VOLTS):
            raise ValueError(f"--prbs-v must be in [0, {options.PRBS_MAX_VOLTS:g}] V, got {self.prbs_v}")
        if any(abs(o) > 40.0 for o in self.ops_deg):
            raise ValueError("operating points must lie within +-40 deg (the evaluation profile's range)")

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["ops_deg"] = list(self.ops_deg)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "ExciteConfig":
        d = dict(d)
        d["ops_deg"] = tuple(float(x) for x in d["ops_deg"])
        return cls(**d)


def segment_signals(cfg: ExciteConfig, index: int, theta_start: float, dt: float):
    """``(ref [n] rad, prbs [n] V, release [n] bool)`` of segment ``index`` starting at
    ``theta_start`` [rad]; ``n = segment_s / dt``. Deterministic in ``(cfg.seed, index)``."""
    n = int(round(cfg.segment_s / dt))
    t = np.arange(n) * dt
    op = math.radians(cfg.ops_deg[index % len(cfg.ops_deg)])
    n_ramp = int(round(cfg.ramp_s / dt))
    n_rel = int(round(cfg.release_s / dt))
    ref = np.full(n, op)
    s = np.clip(t[:n_ramp] / cfg.ramp_s, 0.0, 1.0)
    ref[:n_ramp] = theta_start + (op - theta_start) * 0.5 * (1.0 - np.cos(math.pi * s))
    # Two reference steps inside the hold, towards 0 (a step away from 40 deg would leave the
    # profile's range); at 0 deg one each way.
    step = math.radians(cfg.step_deg)
    hold = np.arange(n_ramp, n - n_rel)
    a, b = hold[len(hold) // 3], hold[2 * len(hold) // 3]
    toward = -math.copysign(step, op) if op != 0.0 else step
    ref[a:b] = op + toward
    if op == 0.0:
        ref[b : n - n_rel] = op - step
    rng = np.random.default_rng([cfg.seed, index])
    prbs = np.zeros(n)
    k = n_ramp
    while k < n - n_rel:
        hold_len = int(rng.integers(1, 5))
        prbs[k : k + hold_len] = cfg.prbs_v * rng.choice((-1.0, 1.0))
        k += hold_len
    prbs[n - n_rel :] = 0.0
    release = np.zeros(n, bool)
    release[n - n_rel :] = True
    return ref, prbs, release


def _feedforward(plant, ref):
    """Nominal holding voltage of each reference angle ``ref [n]`` [rad] -> ``[n]`` [V]."""
    return np.asarray(steady_state_voltage(plant, jnp.asarray(ref, jnp.float32)), np.float64)


def _run_segment(device, cfg: ExciteConfig, index: int, plant) -> str:
    """One segment on ``device`` (a :class:`~aero_jax.hardware.host_env.Device`); returns
    ``"done"`` or ``"aborted"`` (safety pitch limit). Every period is logged."""
    dt = float(plant.dt)
    ref, prbs, release = segment_signals(cfg, index, device.theta, dt)
    ff = _feedforward(plant, ref)
    soft = math.radians(cfg.soft_limit_deg)
    device.events("segment_start", segment=index, op_deg=cfg.ops_deg[index % len(cfg.ops_deg)])
    integral = 0.0
    for k in range(len(ref)):
        theta, rate = device.theta, (device.theta - device.prev_theta) / dt
        if abs(theta) >= device.safety.pitch_limit:
            device.stop_motors("safety pitch limit during excitation")
            device.safety_stops += 1
            device.log_row(
                phase="excite", iteration=index, step=k, target_rad=float(ref[k]), action=0.0, safety_stop=True
            )
            device.events("segment_aborted", segment=index, step=k, pitch_deg=round(math.degrees(theta), 3))
            device.settle(mode="recover")
            return "aborted"
        if release[k]:
            v, u = 0.0, 0.0
        else:
            u = float(prbs[k]) if abs(theta) < soft else 0.0
            err = float(ref[k]) - theta
            integral = float(np.clip(integral + cfg.ki * err * dt, -cfg.i_max, cfg.i_max))
            v = float(ff[k]) + cfg.kp * err - cfg.kd * rate + integral + u
        device.period(v)
        device.log_row(phase="excite", iteration=index, step=k, target_rad=float(ref[k]), action=u)
    settled = device.settle()
    device.events("segment_done", segment=index, settled=bool(settled))
    return "done"


def finished_segments(events_path) -> set[int]:
    """Segments with a ``segment_done`` or ``segment_aborted`` event (a line cut by a crash is
    skipped)."""
    done = set()
    path = Path(events_path)
    if not path.is_file():
        return done
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("event") in ("segment_done", "segment_aborted"):
            done.add(int(rec["segment"]))
    return done


def _load_plan(out) -> dict | None:
    """The ``excite.json`` of ``out`` or None; ``ValueError`` if it is damaged."""
    path = Path(out) / PLAN_FILE
    if not path.is_file():
        return None
    try:
        plan = json.loads(path.read_text())
        ExciteConfig.from_json(plan["config"])
        return plan
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a readable excitation plan ({type(err).__name__}: {err})") from None


def run_excite(backend, clock, safety, out, cfg: ExciteConfig, plant, backend_info: dict, log_fault=None) -> dict:
    """Run (or continue) the plan ``cfg`` in ``out`` inside a :class:`Device`. Returns a
    summary dict. A plan already in ``out`` must equal ``cfg`` (``ValueError`` otherwise)."""
    out = Path(out)
    plan = _load_plan(out)
    if plan is not None and ExciteConfig.from_json(plan["config"]) != cfg:
        raise ValueError(
            f"{out / PLAN_FILE}: holds another plan ({plan['config']}); rerun with the same "
            f"arguments to continue it, or choose a new --out"
        )
    done = finished_segments(out / "events.jsonl")
    todo = [i for i in range(cfg.n_segments) if i not in done]
    if not todo:
        return {"out": str(out), "segments": cfg.n_segments, "done_now": 0, "complete": True}
    out.mkdir(parents=True, exist_ok=True)
    session = {
        "backend": backend_info,
        "max_voltage": safety.voltage_limit,
        "pitch_limit_deg": math.degrees(safety.pitch_limit),
        "start_segment": todo[0],
    }
    if plan is None:
        plan = {"config": cfg.to_json(), "dt": float(plant.dt), "sessions": []}
    plan["sessions"].append(session)
    atomic_write_json(out / PLAN_FILE, plan)
    events = EventLog(out / "events.jsonl", clock, fault=log_fault)
    transitions = TransitionLog(out / "transitions.csv", fault=log_fault)
    status = {}
    try:
        with Device(backend, clock, safety, transitions, events, period=float(plant.dt), plant=plant) as device:
            device.settle()  # start from rest: the first ramp begins at a known pose
            for i in todo:
                status[i] = _run_segment(device, cfg, i, plant)
                transitions.sync()
    finally:
        close_quietly(transitions, events)
    return {
        "out": str(out),
        "segments": cfg.n_segments,
        "done_now": len(status),
        "aborted": [i for i, s in status.items() if s == "aborted"],
        "complete": len(finished_segments(out / "events.jsonl")) >= cfg.n_segments,
    }


def cmd_excite(args) -> int:
    """The ``excite`` subcommand (``aero_jax.hardware.cli``); ``options.UsageError`` for bad input."""
    options.validate_args(args)
    cfg = ExciteConfig(seconds=args.seconds, segment_s=args.segment_s, prbs_v=args.prbs_v, seed=args.excite_seed)
    try:
        cfg.validate()
        plan = _load_plan(args.out)
    except ValueError as err:
        raise options.UsageError(options.one_line(err)) from None
    if plan is not None and ExciteConfig.from_json(plan["config"]) != cfg:
        raise options.UsageError(
            f"{Path(args.out) / PLAN_FILE}: holds another plan ({plan['config']}); "
            f"rerun with the same arguments to continue it, or choose a new --out"
        )
    plant = env_lib.make_params("baseline").plant  # the nominal model: only the feed-forward uses it
    safety = options.safety_from_args(args)
    backend, clock, info = options.build_device(args, plant)
    with locks.hold(args.out, info):  # one process per output directory and per device
        summary = run_excite(backend, clock, safety, args.out, cfg, plant, info, options.log_fault_from_args(args))
    print(json.dumps(summary))
    return 0


def add_arguments(p) -> None:
    """The ``excite`` options beyond the device's (:func:`options.add_device_arguments`)."""
    p.add_argument("--out", required=True, help="output directory (an existing one is continued)")
    p.add_argument(
        "--seconds",
        type=float,
        default=ExciteConfig.seconds,
        help="excitation time, settling not counted [s] (whole segments)",
    )
    p.add_argument("--segment-s", type=float, default=ExciteConfig.segment_s, help="segment length [s]")
    p.add_argument("--prbs-v", type=float, default=ExciteConfig.prbs_v, help="random excitation amplitude [V]")
    p.add_argument("--excite-seed", type=int, default=ExciteConfig.seed, help="seed of the random excitation (>= 0)")
