"""``python -m aero_jax.hardware {eval,train,check}``: the device commands.

    python -m aero_jax.hardware eval  --backend sim|quanser --policy PATH [--arm A --seed S] [--out DIR]
    python -m aero_jax.hardware train --backend sim|quanser [--policy PATH] --steps N --out DIR
                                      [--resume] [--no-realtime]
    python -m aero_jax.hardware check --backend quanser     # the sign of the pitch encoder

``--policy`` is a sweep's output directory (``policies.json``: pick the run with ``--arm`` and
``--seed``) or a hardware run's own directory (its latest checkpoint).

On the twin, ``--fault NAME[@READ]`` (repeatable) rehearses a fault: drop, stale, stuck,
overrun, watchdog, hang, slip, amp, logfail (``aero_jax.hardware.sim.FAULT_NAMES``).

Exit codes: 0 done; 2 bad input (one line naming the argument or file, nothing written);
1 the run was stopped safely by a fault (one line, details in events.jsonl); 130 Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
from pathlib import Path

from aero_jax.hardware.safety import QUANSER_RECOMMENDED_VOLTAGE, ABSOLUTE_MAX_VOLTAGE, SafetyConfig

DEFAULT_PRESET = "new_setting+action_penalty"


class UsageError(Exception):
    """Bad input: ``main`` prints the one-line message and exits with 2."""


def _one_line(err: BaseException) -> str:
    text = str(err).strip() or type(err).__name__
    return " ".join(text.split())


def _kv(text: str):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        value = json.loads(v)
    except json.JSONDecodeError:
        value = v
    return k.strip(), value


def _common(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("device")
    g.add_argument("--backend", choices=("sim", "quanser"), required=True)
    g.add_argument("--plant", type=Path, default=None, metavar="FILE.toml",
                   help="plant overrides ([plant] table, e.g. from python -m aero_jax.identify) for the "
                        "model: the sim twin's plant and the in-simulation evaluations")
    g.add_argument("--no-realtime", action="store_true",
                   help="sim only: a fake clock, as fast as the CPU allows")
    g.add_argument("--max-voltage", type=float, default=None,
                   help=f"voltage limit [V] (<= {ABSOLUTE_MAX_VOLTAGE:g}); default {ABSOLUTE_MAX_VOLTAGE:g} on "
                        f"sim, {QUANSER_RECOMMENDED_VOLTAGE:g} (Quanser's recommendation) on quanser")
    g.add_argument("--safety-pitch-deg", type=float, default=55.0,
                   help="|pitch| at which the loop writes 0 V and ends the episode [deg]; keep it "
                        "below the mechanical stop")
    g.add_argument("--safety-stop", choices=("terminate", "truncate"), default="terminate",
                   help="how the learner sees a safety stop (SafetyConfig.stop_mode)")
    g.add_argument("--stop-cap", type=float, default=100.0,
                   help="termination scaling cap at a safety stop [steps] (1/(1-gamma))")
    g.add_argument("--max-overruns", type=int, default=10, help="overruns allowed per rollout/evaluation")
    g.add_argument("--watchdog-s", type=float, default=0.5, help="HIL watchdog timeout [s]")
    g.add_argument("--stuck-steps", type=int, default=50,
                   help="periods of an unchanged reading under a varying drive = stuck sensor (0: off)")
    g.add_argument("--board-id", default="0", help='quanser board identifier ("0"; QLabs: '
                                                  '"0@tcpip://localhost:18950")')
    g.add_argument("--pitch-sign", type=float, default=1.0, choices=(1.0, -1.0),
                   help="quanser: -1 if positive voltage lowers the encoder pitch (see `check`)")
    g.add_argument("--amp-fault-inputs", default="0,1", metavar="CH,CH|none",
                   help="quanser: digital inputs read back as the amplifier fault flags (1 = fault); "
                        "'none' to skip the read-back")
    g.add_argument("--call-timeout-s", type=float, default=None,
                   help="deadline of one backend call [s] (default 1; 0: none): a device that stops "
                        "answering becomes a fault")
    s = p.add_argument_group("sim backend (the hardware twin)")
    s.add_argument("--sensor-noise-deg", type=float, default=0.0625, help="encoder noise std [deg]")
    s.add_argument("--no-quantize", action="store_true", help="report the exact angle, not encoder counts")
    s.add_argument("--latency-s", type=float, default=0.02, help="actuation dead time [s] (k steps: k*0.1)")
    s.add_argument("--mismatch", type=_kv, nargs="*", default=[], metavar="FIELD=FACTOR",
                   help="multiply Aero2Params fields of the twin, e.g. Jp=1.1 Dp=0.8")
    s.add_argument("--sim-seed", type=int, default=0)
    s.add_argument("--fault", action="append", default=[], metavar="NAME[@READ]",
                   help="inject a fault into the twin at read READ (default 20; one read per 0.1 s), "
                        "repeatable; NAME: drop, stale, stuck, overrun, watchdog, hang, slip, amp, logfail")
    p.add_argument("--log-level", default="INFO")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m aero_jax.hardware", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    e = sub.add_parser("eval", help="the 80 s evaluation profile on the device")
    _common(e)
    e.add_argument("--policy", required=True, help="sweep output dir or hardware run dir")
    e.add_argument("--arm", default=None, help="the arm of a sweep output")
    e.add_argument("--seed", type=int, default=None, help="the seed index in a sweep output (default 0)")
    e.add_argument("--out", default="hardware_eval")

    t = sub.add_parser("train", help="PPO on the device")
    _common(t)
    t.add_argument("--policy", default=None, help="start from this policy (sweep dir or hardware run dir)")
    t.add_argument("--arm", default=None, help="the arm of a sweep output given as --policy")
    t.add_argument("--seed", type=int, default=None, help="seed index of the policy in a sweep (default 0)")
    t.add_argument("--preset", default=None, help=f"formulation without --policy (default {DEFAULT_PRESET})")
    t.add_argument("--set", type=_kv, nargs="*", default=[], metavar="FIELD=VALUE",
                   help="formulation/plant overrides for env.make_params")
    t.add_argument("--steps", type=int, required=True, help="training steps (rounded up to whole rollouts)")
    t.add_argument("--out", required=True)
    t.add_argument("--resume", action="store_true")
    t.add_argument("--train-seed", type=int, default=0)
    t.add_argument("--label", default=None, help="the run's name in summary.json")
    for name in ("n_steps", "batch_size", "n_epochs", "eval_freq"):
        t.add_argument("--" + name.replace("_", "-"), type=int, default=None, dest=name,
                       help=f"PPOConfig.{name} (default: SB3's, PPOConfig)")

    c = sub.add_parser("check", help="apply a small voltage and report the sign of the pitch response")
    _common(c)
    c.add_argument("--volts", type=float, default=3.0)
    c.add_argument("--seconds", type=float, default=1.0)

    x = sub.add_parser("excite", help="the excitation experiment for `python -m aero_jax.identify`")
    _common(x)
    from aero_jax.hardware.excite import add_arguments as _excite_arguments

    _excite_arguments(x)
    return parser


# --------------------------------------------------------------------------------------


def safety_from_args(args) -> SafetyConfig:
    vmax = args.max_voltage
    if vmax is None:
        vmax = QUANSER_RECOMMENDED_VOLTAGE if args.backend == "quanser" else ABSOLUTE_MAX_VOLTAGE
    extra = {} if args.call_timeout_s is None else {"call_timeout_s": args.call_timeout_s}
    try:
        return SafetyConfig(max_voltage=vmax, pitch_limit=math.radians(args.safety_pitch_deg),
                            stop_mode=args.safety_stop, stop_cap=args.stop_cap,
                            max_overruns=args.max_overruns, watchdog_timeout=args.watchdog_s,
                            stuck_steps=args.stuck_steps, **extra)
    except ValueError as err:
        raise UsageError(_one_line(err)) from None


def faults_from_args(args):
    """The twin's :class:`~aero_jax.hardware.sim.Faults` from ``--fault`` (UsageError if bad)."""
    from aero_jax.hardware.sim import Faults, parse_fault

    faults = Faults()
    for text in args.fault:
        try:
            faults = parse_fault(text, faults)
        except ValueError as err:
            raise UsageError(_one_line(err)) from None
    return faults


def _amp_inputs(text: str) -> tuple:
    if str(text).strip().lower() in ("none", ""):
        return ()
    try:
        chans = tuple(int(c) for c in str(text).split(","))
    except ValueError:
        chans = (-1,)
    if any(c < 0 for c in chans):
        raise UsageError(f"--amp-fault-inputs: expected comma-separated channel numbers >= 0 or 'none', "
                         f"got {text!r}")
    return chans


def validate_args(args) -> None:
    """Everything that can be checked before a file is written or JAX does any work: one
    :class:`UsageError` per problem, naming the argument, the value and the valid choices."""
    if args.no_realtime and args.backend != "sim":
        raise UsageError("--no-realtime is for the sim backend only: the real Aero 2 runs in real time")
    if args.fault and args.backend != "sim":
        raise UsageError(f"--fault is for the sim backend only (got --backend {args.backend}): faults are "
                         f"rehearsed on the twin")
    faults_from_args(args)
    _amp_inputs(args.amp_fault_inputs)
    safety_from_args(args)
    if getattr(args, "steps", 1) is not None and getattr(args, "steps", 1) <= 0:
        raise UsageError(f"--steps must be a positive number of training steps, got {args.steps}")
    out = getattr(args, "out", None)
    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory; choose a directory path")
    policy = getattr(args, "policy", None)
    if policy is not None and not Path(policy).is_dir():
        raise UsageError(f"--policy {policy}: no such directory (a sweep output with "
                         f"policies.json, or a hardware run with run.json)")
    if args.backend == "quanser":
        from aero_jax.hardware.quanser import import_hil

        try:
            import_hil()
        except ImportError as err:
            raise UsageError(f"--backend quanser: {_one_line(err)}") from None


def build_device(args, plant_params):
    """``(backend, clock, info)`` from the command line."""
    from aero_jax.hardware.realtime import FakeClock, RealClock

    if args.no_realtime and args.backend != "sim":
        raise UsageError("--no-realtime is for the sim backend only: the real Aero 2 runs in real time")
    clock = FakeClock() if args.no_realtime else RealClock()
    if args.backend == "sim":
        from aero_jax.hardware.sim import SimBackend, SimConfig

        faults = faults_from_args(args)
        try:
            cfg = SimConfig(sensor_noise_std=math.radians(args.sensor_noise_deg), quantize=not args.no_quantize,
                            latency_s=args.latency_s, mismatch=dict(args.mismatch), seed=args.sim_seed,
                            watchdog_timeout=args.watchdog_s, faults=faults)
            backend = SimBackend(plant_params, clock, cfg)
        except ValueError as err:
            raise UsageError(_one_line(err)) from None
        info = {"name": "sim", "realtime": not args.no_realtime, "sensor_noise_deg": args.sensor_noise_deg,
                "quantize": cfg.quantize, "latency_s": cfg.latency_s, "mismatch": cfg.mismatch,
                "seed": cfg.seed, "faults": list(args.fault)}
        return backend, clock, info
    from aero_jax.hardware.quanser import QuanserBackend

    info = {"name": "quanser", "board_id": args.board_id, "watchdog_s": args.watchdog_s,
            "pitch_sign": args.pitch_sign, "amp_fault_inputs": list(_amp_inputs(args.amp_fault_inputs))}
    return (QuanserBackend(board_id=args.board_id, watchdog_timeout=args.watchdog_s,
                           pitch_sign=args.pitch_sign, amp_fault_inputs=_amp_inputs(args.amp_fault_inputs)),
            clock, info)


def log_fault_from_args(args):
    """A :class:`~aero_jax.hardware.logs.DiskFull` for ``--fault logfail@N``, else None."""
    at = faults_from_args(args).log_fail_at if args.backend == "sim" else None
    if at is None:
        return None
    from aero_jax.hardware.logs import DiskFull

    return DiskFull(at)


def resolve_policy(path, arm, seed):
    """``(params numpy dict, spec, hidden, description)`` of a sweep run or a hardware run.

    Every problem with ``path`` (a damaged index, ``run.json`` or checkpoint, an unknown arm or
    seed, ``--arm``/``--seed`` given for a hardware run) is a :class:`UsageError`."""
    from aero_jax.learner import policy_files  # imports orbax's checkpoint support: slow

    path = Path(path)
    if (path / policy_files.POLICIES_INDEX).is_file():
        try:
            index = policy_files.read_policies_index(path)
        except (OSError, ValueError) as err:  # CheckpointError is a ValueError
            raise UsageError(f"--policy {path}: {_one_line(err)}") from None
        arms, n_seeds = index["arms"], index["seeds"]
        if arm is None:
            if len(arms) != 1:
                raise UsageError(f"{path}: pick the run with --arm (one of: {', '.join(arms)}) "
                                 f"and --seed (0..{n_seeds - 1})")
            arm = arms[0]
        seed = 0 if seed is None else seed
        try:
            lp = policy_files.load_policy(path, arm, seed)
            spec = index["specs"][arm]
        except (ValueError, KeyError, FileNotFoundError) as err:  # unknown arm/seed, damaged files
            raise UsageError(f"--policy {path}: {_one_line(err)}") from None
        return lp.params, spec, tuple(lp.hidden), f"{path} arm={arm} seed={seed}"
    if (path / "run.json").is_file():
        from aero_jax.hardware.train import load_run_policy

        if arm is not None or seed is not None:
            raise UsageError(f"--policy {path} is a hardware run (one policy, its latest checkpoint): "
                             f"--arm and --seed are for a sweep output; drop them")
        try:
            params, spec, config = load_run_policy(path)
        except (ValueError, FileNotFoundError) as err:  # damaged run.json or checkpoint, none yet
            raise UsageError(f"--policy {path}: {_one_line(err)}") from None
        return params, spec, tuple(config.hidden), f"{path} (hardware run)"
    raise UsageError(f"--policy {path}: neither a sweep output (no {policy_files.POLICIES_INDEX}) nor a "
                     f"hardware run (no run.json)")


def _env_params(spec, where, plant_file=None):
    from aero_jax.task import env as env_lib

    try:
        return env_lib.make_params(spec["preset"], where=where, plant_file=plant_file, **spec.get("overrides", {}))
    except (ValueError, KeyError, TypeError) as err:
        raise UsageError(_one_line(err)) from None


def cmd_eval(args) -> int:
    import jax

    from aero_jax.learner import ppo
    from aero_jax.store.files import atomic_write_json
    from aero_jax.hardware.device_eval import run_device_eval
    from aero_jax.hardware.host_env import Device
    from aero_jax.hardware.logs import EventLog, TransitionLog, close_quietly
    from aero_jax.hardware.plots import plot_trace
    from aero_jax.hardware.policy_np import NumpyPolicy

    validate_args(args)
    params, spec, _, source = resolve_policy(args.policy, args.arm, args.seed)
    env_params = _env_params(spec, str(args.policy), args.plant)
    backend, clock, info = build_device(args, env_params.plant)
    safety = safety_from_args(args)
    log_fault = log_fault_from_args(args)
    out = Path(args.out)  # validated: everything above wrote nothing
    out.mkdir(parents=True, exist_ok=True)
    events = EventLog(out / "events.jsonl", clock, fault=log_fault)
    transitions = TransitionLog(out / "transitions.csv", fault=log_fault)
    try:
        with Device(backend, clock, safety, transitions, events,
                    period=float(env_params.plant.dt)) as device:
            ev = run_device_eval(device, env_params, NumpyPolicy(params))
    finally:
        close_quietly(transitions, events)
    model = jax.device_get(ppo.evaluate_policy(jax.tree.map(jax.numpy.asarray, params), env_params))
    ev.save(out / "eval_trace.npz")
    metrics = {"policy": source, "spec": spec, "backend": info, **ev.metrics(),
               "model": {"deviation_deg": float(model.deviation_deg), "voltage": float(model.voltage)}}
    atomic_write_json(out / "eval_metrics.json", metrics)
    plot_trace(out / "eval_trace.png", ev.theta, ev.target, ev.voltage,
               title=f"{source} on {info['name']}: {ev.deviation_deg:.2f} deg, {ev.voltage_mean:.2f} V")
    print(json.dumps({k: metrics[k] for k in ("deviation_deg", "voltage", "crashed")} |
                     {"model_deviation_deg": metrics["model"]["deviation_deg"], "out": str(out)}))
    return 0


def cmd_train(args) -> int:
    from aero_jax.learner import ppo
    from aero_jax.hardware.train import TrainSetup, train, validate_setup

    validate_args(args)
    init_params, init_from = None, None
    overrides = dict(args.set)
    if args.policy is not None:
        if args.preset is not None or overrides:
            raise UsageError("--policy brings its own formulation; drop --preset/--set")
        init_params, spec, hidden, init_from = resolve_policy(args.policy, args.arm, args.seed)
    else:
        if args.arm is not None or args.seed is not None:
            raise UsageError("--arm and --seed pick a policy from the sweep output given as --policy; "
                             "there is no --policy")
        spec = {"preset": args.preset or DEFAULT_PRESET, "overrides": overrides}
        hidden = None
    if args.plant is not None:  # recorded in run.json with the run's formulation
        from aero_jax.config import ConfigError, read_plant_file

        try:
            spec = {**spec, "overrides": {**read_plant_file(args.plant), **spec.get("overrides", {})}}
        except ConfigError as err:
            raise UsageError(_one_line(err)) from None
    ppo_over = {k: getattr(args, k) for k in ("n_steps", "batch_size", "n_epochs", "eval_freq")
                if getattr(args, k) is not None}
    if hidden is not None:
        ppo_over["hidden"] = list(hidden)
    try:
        config = ppo.PPOConfig.from_defaults(where="hardware train", **ppo_over)
    except ValueError as err:
        raise UsageError(_one_line(err)) from None
    setup = TrainSetup(out=Path(args.out), steps=args.steps, spec=spec, config=config,
                       safety=safety_from_args(args), seed=args.train_seed, resume=args.resume,
                       init_params=init_params, init_from=init_from, label="",
                       log_fault=log_fault_from_args(args))
    env_params = _env_params(spec, "hardware train")
    try:
        validate_setup(setup)  # an existing checkpoint, --resume with another formulation, ...
    except (ValueError, FileExistsError) as err:
        raise UsageError(_one_line(err)) from None
    backend, clock, info = build_device(args, env_params.plant)
    kind = "hardware twin" if info["name"] == "sim" else "real Aero 2"
    setup.label = args.label or f"{spec['preset']} ({kind})" + (f", from {init_from}" if init_from else "")
    setup.backend_info = info
    summary = train(backend, clock, setup)
    print(json.dumps({k: summary.get(k) for k in ("arm", "steps_to_4", "deviation", "voltage", "steps", "wall_s")}))
    return 0


def cmd_check(args) -> int:
    """Hold 0 V for 1 s, apply ``+volts`` to motor 0 (``-volts`` to motor 1), report the pitch
    change and its sign, 0 V, settle, stop."""
    from aero_jax.task import env as env_lib
    from aero_jax.hardware.host_env import Device

    class _Events:
        def __call__(self, event, level=logging.INFO, **f):
            logging.getLogger("aero_jax.hardware").log(level, "%s %s", event, f)

    validate_args(args)
    plant = env_lib.make_params("baseline").plant
    backend, clock, _ = build_device(args, plant)
    safety = safety_from_args(args)
    with Device(backend, clock, safety, None, _Events(), period=float(plant.dt)) as device:
        device.hold(10, "hold")
        before = device.theta
        for _ in range(max(1, int(round(args.seconds / float(plant.dt))))):
            device.period(args.volts)
            if abs(device.theta) >= safety.pitch_limit:
                break
        moved = device.theta - before
        device.stop_motors("check done")
        device.settle()
    sign = "+1 (as the model assumes)" if moved > 0 else "-1: pass --pitch-sign -1"
    print(json.dumps({"volts": args.volts, "pitch_change_deg": round(math.degrees(moved), 3),
                      "pitch_sign": sign if abs(moved) > 1e-6 else "no motion: check the amplifier"}))
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)  # orbax logs ~10 INFO lines per save

    def _term(signum, frame):  # SIGTERM takes the same safe-stop path as Ctrl-C
        raise SystemExit(128 + signum)

    from aero_jax.hardware.backend import HardwareFault

    old_term = signal.signal(signal.SIGTERM, _term)
    try:
        return COMMANDS[args.command](args)
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the stop sequence ran (0 V, amplifier disabled, device closed; each step "
              "and any failure in events.jsonl)", file=sys.stderr)
        return 130
    except (HardwareFault, OSError) as err:  # the device is stopped: Device's exit ran the sequence
        print(f"stopped safely after a fault: {type(err).__name__}: {_one_line(err)} (see events.jsonl)",
              file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, old_term)


COMMANDS = {"eval": cmd_eval, "train": cmd_train, "check": cmd_check,
            "excite": lambda args: __import__("aero_jax.hardware.excite", fromlist=["cmd_excite"]).cmd_excite(args)}
"""Subcommand name -> function(args) -> exit code (a new subcommand adds itself here and in
:func:`build_parser`)."""
