"""``python -m aero_jax.hardware {eval,train,check,excite}``: the device commands.

    python -m aero_jax.hardware eval   --backend sim|quanser --policy PATH [--arm A --seed S] [--out DIR]
                                       # default DIR: ./results/hardware_eval/POLICY[_ARM_seedS]_BACKEND
    python -m aero_jax.hardware train  --backend sim|quanser [--policy PATH] --steps N --out DIR
                                       [--resume] [--no-realtime]
    python -m aero_jax.hardware check  --backend sim|quanser [--volts V --seconds S]  # the pitch encoder's sign
    python -m aero_jax.hardware excite --backend sim|quanser --out DIR [--seconds N]  # for identify

``--policy`` is a sweep's output directory (``policies.json``: pick the run with ``--arm`` and
``--seed``) or a hardware run's own directory (its latest checkpoint). ``eval`` writes under
``./results/hardware_eval/`` by default, as the sweep does under ``./results/NAME`` (a name
already taken gets ``_2``, ``_3``, ...). ``excite`` records the
data ``python -m aero_jax.identify`` fits the plant to (:mod:`aero_jax.hardware.excite`).

On the twin, ``--fault NAME[@READ]`` (repeatable) rehearses a fault: drop, stale, stuck,
overrun, watchdog, hang, slip, amp, logfail (``aero_jax.hardware.sim.FAULT_NAMES``).

Exit codes: 0 done; 2 bad input (one line naming the argument or file, nothing written);
1 the run was stopped safely by a fault (one line, details in events.jsonl); 130 Ctrl-C;
4 the stop itself could not complete (a hung or unplugged device: 0 V, the amplifier's disable or
the close failed; from then on only the HIL watchdog, ``--watchdog-s``, cuts the drive), whatever
else happened.
The options every subcommand shares, and their checks: :mod:`aero_jax.hardware.options`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import signal
import sys
from pathlib import Path
from typing import Callable, NamedTuple

import jax

from aero_jax.config import ConfigError, read_plant_file
from aero_jax.hardware import excite, locks
from aero_jax.hardware.backend import HardwareFault
from aero_jax.hardware.device_eval import run_device_eval
from aero_jax.hardware.host_env import DEVICES_OPENED, INCOMPLETE_STOPS, Device
from aero_jax.hardware.interrupts import INTERRUPTS
from aero_jax.hardware.logs import EventLog, TransitionLog, close_quietly
from aero_jax.hardware.options import (
    OneLineParser,
    UsageError,
    add_device_arguments,
    build_device,
    log_fault_from_args,
    one_line,
    parse_kv,
    safety_from_args,
    validate_args,
)
from aero_jax.hardware.plots import plot_trace
from aero_jax.hardware.policy_np import NumpyPolicy
from aero_jax.hardware.train import TrainSetup, load_run_policy, read_run_file, train, validate_setup
from aero_jax.learner import policy_files, ppo
from aero_jax.store import file_names, provenance
from aero_jax.store.files import atomic_write_json
from aero_jax.task import env as env_lib

DEFAULT_PRESET = "new_setting+action_penalty"


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="python -m aero_jax.hardware", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)

    e = sub.add_parser("eval", help="the 80 s evaluation profile on the device")
    add_device_arguments(e)
    e.add_argument("--policy", required=True, help="sweep output dir or hardware run dir")
    e.add_argument("--arm", default=None, help="the arm of a sweep output")
    e.add_argument("--seed", type=int, default=None, help="the seed index in a sweep output (default 0)")
    e.add_argument("--out", default=None, help=f"default ./{EVAL_ROOT}/POLICY[_ARM_seedS]_BACKEND")

    t = sub.add_parser("train", help="PPO on the device")
    add_device_arguments(t)
    t.add_argument("--policy", default=None, help="start from this policy (sweep dir or hardware run dir)")
    t.add_argument("--arm", default=None, help="the arm of a sweep output given as --policy")
    t.add_argument("--seed", type=int, default=None, help="seed index of the policy in a sweep (default 0)")
    t.add_argument("--preset", default=None, help=f"formulation without --policy (default {DEFAULT_PRESET})")
    t.add_argument(
        "--set",
        type=parse_kv,
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="formulation/plant overrides for env.make_params",
    )
    t.add_argument("--steps", type=int, required=True, help="training steps (rounded up to whole rollouts)")
    t.add_argument("--out", required=True)
    t.add_argument("--resume", action="store_true")
    t.add_argument(
        "--fallback",
        action="store_true",
        help="with --resume: when the newest checkpoint is damaged (or latest.json deleted), resume "
        "from the newest intact one",
    )
    t.add_argument("--train-seed", type=int, default=None, help="the run's seed (default 0; a resume keeps the run's)")
    t.add_argument("--label", default=None, help="the run's name in summary.json")
    for name in ("n_steps", "batch_size", "n_epochs", "eval_freq"):
        t.add_argument(
            "--" + name.replace("_", "-"),
            type=int,
            default=None,
            dest=name,
            help=f"PPOConfig.{name} (default: SB3's, PPOConfig)",
        )

    c = sub.add_parser("check", help="apply a small voltage and report the sign of the pitch response")
    add_device_arguments(c)
    c.add_argument("--volts", type=float, default=3.0)
    c.add_argument("--seconds", type=float, default=1.0)

    x = sub.add_parser("excite", help="the excitation experiment for `python -m aero_jax.identify`")
    add_device_arguments(x)
    excite.add_arguments(x)
    # Every subcommand's own usage under the overview (it listed `check --backend quanser` only);
    # `python -m aero_jax.hardware COMMAND --help` explains each option.
    parser.epilog = "usage of each subcommand (COMMAND --help for its options):\n\n" + "\n".join(
        p.format_usage().replace("usage: ", "  ") for p in (e, t, c, x)
    )
    return parser


# --------------------------------------------------------------------------------------


class ResolvedPolicy(NamedTuple):
    params: dict
    """numpy params."""
    spec: dict
    hidden: tuple
    source: str
    """What was loaded, in words (recorded)."""
    name: str
    """A short name for a folder: ``POLICY_ARM_seedS`` (a sweep's run) or ``RUN`` (a hardware run)."""


EVAL_ROOT = "results/hardware_eval"
"""Where ``eval`` writes without ``--out`` (relative to the current directory)."""


def default_eval_out(name: str, backend: str, root=EVAL_ROOT) -> Path:
    """``root/NAME_BACKEND``, or with ``_2``, ``_3``, ... if that is taken (one evaluation a
    folder: the logs of a folder are appended to). ``NAME_BACKEND`` becomes a directory name by
    the project's one rule, :func:`aero_jax.store.file_names.file_name` (``a/b`` is ``a%2Fb``):
    two arms get two directories, where the earlier own rule wrote ``a/b``, ``a|b`` and ``a_b`` all
    as ``a_b``."""
    base = Path(root) / file_names.file_name(f"{name}_{backend}")
    out, k = base, 1
    while out.exists():
        k += 1
        out = base.with_name(f"{base.name}_{k}")
    return out


def _resolve_policy(path, arm, seed) -> ResolvedPolicy:
    """``(params numpy dict, spec, hidden, description, name)`` of a sweep run or a hardware run.

    Every problem with ``path`` (a damaged index, ``run.json`` or checkpoint, an unknown arm or
    seed, ``--arm``/``--seed`` given for a hardware run) is a :class:`UsageError`."""
    path = Path(path)
    if (path / policy_files.POLICIES_INDEX).is_file():
        try:
            index = policy_files.read_policies_index(path)
        except (OSError, ValueError) as err:  # CheckpointError is a ValueError
            raise UsageError(f"--policy {path}: {one_line(err)}") from None
        arms, n_seeds = index["arms"], index["seeds"]
        if arm is None:
            if len(arms) != 1:
                raise UsageError(
                    f"{path}: pick the run with --arm (one of: {', '.join(arms)}) and --seed (0..{n_seeds - 1})"
                )
            arm = arms[0]
        seed = 0 if seed is None else seed
        try:
            lp = policy_files.load_policy(path, arm, seed)
            spec = index["specs"][arm]
        except (ValueError, KeyError, FileNotFoundError) as err:  # unknown arm/seed, damaged files
            raise UsageError(f"--policy {path}: {one_line(err)}") from None
        return ResolvedPolicy(
            lp.params,
            spec,
            tuple(lp.hidden),
            f"{path} arm={arm} seed={seed}",
            f"{path.resolve().name}_{arm}_seed{seed}",
        )
    if (path / "run.json").is_file():
        if arm is not None or seed is not None:
            raise UsageError(
                f"--policy {path} is a hardware run (one policy, its latest checkpoint): "
                f"--arm and --seed are for a sweep output; drop them"
            )
        try:
            params, spec, config = load_run_policy(path)
        except (ValueError, FileNotFoundError) as err:  # damaged run.json or checkpoint, none yet
            raise UsageError(f"--policy {path}: {one_line(err)}") from None
        return ResolvedPolicy(params, spec, tuple(config.hidden), f"{path} (hardware run)", path.resolve().name)
    raise UsageError(
        f"--policy {path}: neither a sweep output (no {policy_files.POLICIES_INDEX}) nor a hardware run (no run.json)"
    )


def _env_params(spec, where, plant_file=None):
    try:
        return env_lib.make_params(spec["preset"], where=where, plant_file=plant_file, **spec.get("overrides", {}))
    except (ValueError, KeyError, TypeError) as err:
        raise UsageError(one_line(err)) from None


@dataclasses.dataclass(frozen=True)
class EvalOptions:
    """What an in-process caller of ``eval`` (:func:`main`'s ``eval_options``) may do otherwise
    than the command line, which always runs with the defaults. Neither touches the device's
    numbers: the twin's or the device's run, its scoring and ``eval_trace.npz`` are the same."""

    plot: bool = True
    """Write ``eval_trace.png`` (~12 s a plot on a loaded 2-core machine; the trace is in
    ``eval_trace.npz`` either way)."""
    evaluate_model: Callable | None = None
    """``(params, env_params) -> Metrics``: the JAX model's reference score of the policy (the
    ``model`` entry of ``eval_metrics.json``). Default :func:`aero_jax.learner.ppo.evaluate_policy`
    op by op, which compiles its scan at every call (~35 s); a caller that evaluates many policies
    passes ``jax.jit(ppo.evaluate_policy)``, compiled once per process and shape."""


def cmd_eval(args, options: EvalOptions | None = None) -> int:
    options = options or EvalOptions()
    evaluate_model = options.evaluate_model or ppo.evaluate_policy
    validate_args(args)
    params, spec, _, source, name = _resolve_policy(args.policy, args.arm, args.seed)
    env_params = _env_params(spec, str(args.policy), args.plant)
    backend, clock, info = build_device(args, env_params.plant)
    safety = safety_from_args(args)
    log_fault = log_fault_from_args(args)
    # validated: everything above wrote nothing
    out = Path(args.out) if args.out is not None else default_eval_out(name, info["name"])
    with locks.hold(out, info):  # one process per output directory and per device
        events = EventLog(out / "events.jsonl", clock, fault=log_fault)
        transitions = TransitionLog(out / "transitions.csv", fault=log_fault)
        try:
            with Device(
                backend, clock, safety, transitions, events, period=float(env_params.plant.dt), plant=env_params.plant
            ) as device:
                ev = run_device_eval(device, env_params, NumpyPolicy(params), require_settled=True)
        finally:
            close_quietly(transitions, events)
        model = jax.device_get(evaluate_model(jax.tree.map(jax.numpy.asarray, params), env_params))
        ev.save(out / "eval_trace.npz")
        metrics = {
            "policy": source,
            "spec": spec,
            "backend": info,
            **ev.metrics(),
            "model": {"deviation_deg": float(model.deviation_deg), "voltage": float(model.voltage)},
            **provenance.record(),
        }
        atomic_write_json(out / "eval_metrics.json", metrics)
        if options.plot:
            plot_trace(
                out / "eval_trace.png",
                ev.theta,
                ev.target,
                ev.voltage,
                title=f"{source} on {info['name']}: {ev.deviation_deg:.2f} deg, {ev.voltage_mean:.2f} V",
            )
        print(
            json.dumps(
                {k: metrics[k] for k in ("deviation_deg", "voltage", "crashed")}
                | {"model_deviation_deg": metrics["model"]["deviation_deg"], "out": str(out)}
            )
        )
        return 0


def _check_resume_settings(args, ppo_over: dict) -> None:
    if args.fallback and not args.resume:
        raise UsageError("--fallback chooses the checkpoint a --resume continues from: give --resume too")
    _check_run_settings(args, ppo_over)


def _check_run_settings(args, ppo_over: dict) -> None:
    """``--resume`` with a PPO setting or ``--train-seed`` other than the run's was ignored
    silently (the run's are used): refused, naming the difference."""
    run_file = Path(args.out) / "run.json"
    if not args.resume or not run_file.is_file():
        return
    try:
        run = read_run_file(run_file)
    except ValueError as err:
        raise UsageError(one_line(err)) from None
    given = {**ppo_over, **({"seed": args.train_seed} if args.train_seed is not None else {})}
    recorded = {**run["config"], "seed": run.get("seed", 0)}
    for key, value in given.items():
        if key in recorded and recorded[key] != value:
            flag = "--train-seed" if key == "seed" else "--" + key.replace("_", "-")
            raise UsageError(
                f"--resume {flag} {value}: the run in {args.out} trained with {key} = {recorded[key]} "
                f"({run_file.name}); drop {flag} to continue it, or train into another --out"
            )


def cmd_train(args) -> int:
    validate_args(args)
    init_params, init_from = None, None
    overrides = dict(args.set)
    if args.policy is not None:
        if args.preset is not None or overrides:
            raise UsageError("--policy brings its own formulation; drop --preset/--set")
        init_params, spec, hidden, init_from, _ = _resolve_policy(args.policy, args.arm, args.seed)
    else:
        if args.arm is not None or args.seed is not None:
            raise UsageError(
                "--arm and --seed pick a policy from the sweep output given as --policy; there is no --policy"
            )
        spec = {"preset": args.preset or DEFAULT_PRESET, "overrides": overrides}
        hidden = None
    if args.plant is not None:  # recorded in run.json with the run's formulation
        try:
            spec = {**spec, "overrides": {**read_plant_file(args.plant), **spec.get("overrides", {})}}
        except ConfigError as err:
            raise UsageError(one_line(err)) from None
    ppo_over = {
        k: getattr(args, k) for k in ("n_steps", "batch_size", "n_epochs", "eval_freq") if getattr(args, k) is not None
    }
    _check_resume_settings(args, ppo_over)
    if hidden is not None:
        ppo_over["hidden"] = list(hidden)
    try:
        config = ppo.PPOConfig.from_defaults(where="hardware train", **ppo_over)
    except ValueError as err:
        raise UsageError(one_line(err)) from None
    setup = TrainSetup(
        out=Path(args.out),
        steps=args.steps,
        spec=spec,
        config=config,
        safety=safety_from_args(args),
        seed=args.train_seed or 0,
        resume=args.resume,
        fallback=args.fallback,
        init_params=init_params,
        init_from=init_from,
        label="",
        log_fault=log_fault_from_args(args),
    )
    env_params = _env_params(spec, "hardware train")
    backend, clock, info = build_device(args, env_params.plant)  # opens nothing
    kind = "hardware twin" if info["name"] == "sim" else "real Aero 2"
    setup.label = args.label or f"{spec['preset']} ({kind})" + (f", from {init_from}" if init_from else "")
    setup.backend_info = info
    try:
        validate_setup(setup)  # an existing checkpoint, --resume with another formulation or device settings
    except (ValueError, FileExistsError) as err:
        raise UsageError(one_line(err)) from None
    with locks.hold(setup.out, info):  # one process per output directory and per device
        summary = train(backend, clock, setup)
    print(json.dumps({k: summary.get(k) for k in ("arm", "steps_to_4", "deviation", "voltage", "steps", "wall_s")}))
    return 0


def cmd_check(args) -> int:
    """Hold 0 V for 1 s, apply ``+volts`` to motor 0 (``-volts`` to motor 1), report the pitch
    change and its sign, 0 V, settle, stop. No files: the events go to ``logging`` only, in the
    format of the other commands (an :class:`EventLog` without a file)."""
    validate_args(args)
    plant = env_lib.make_params("baseline").plant
    backend, clock, _ = build_device(args, plant)
    # The model check off: `check` is the command that asks whether the beam follows a drive at
    # all, and "no motion: check the amplifier" is its answer to a beam that does not.
    safety = dataclasses.replace(safety_from_args(args), model_check_steps=0)
    with Device(backend, clock, safety, None, EventLog(None, clock), period=float(plant.dt), plant=plant) as device:
        device.hold(10, "hold")
        before = device.theta
        for _ in range(max(1, int(round(args.seconds / float(plant.dt))))):
            device.period(args.volts)
            if abs(device.theta) >= safety.pitch_limit:
                break
        moved = device.theta - before
        device.stop_motors("check done", level=logging.INFO)
        device.settle()
    sign = "+1 (as the model assumes)" if moved > 0 else "-1: pass --pitch-sign -1"
    print(
        json.dumps(
            {
                "volts": args.volts,
                "pitch_change_deg": round(math.degrees(moved), 3),
                "pitch_sign": sign if abs(moved) > 1e-6 else "no motion: check the amplifier",
            }
        )
    )
    return 0


def main(argv=None, *, eval_options: EvalOptions | None = None) -> int:
    """The command on ``argv`` (default ``sys.argv[1:]``); its exit status. ``eval_options``: an
    in-process caller's :class:`EvalOptions` for ``eval`` (ignored by the other subcommands)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    logging.getLogger("absl").setLevel(logging.WARNING)  # orbax logs ~10 INFO lines per save
    # JAX's INFO lines ("Unable to initialize backend 'tpu'") are not the device's news; its
    # warnings (a GPU present but unusable) still show.
    logging.getLogger("jax").setLevel(max(logging.WARNING, logging.getLogger().level))

    def _term(signum, frame):  # SIGTERM, SIGHUP and SIGQUIT take the same safe-stop path as Ctrl-C
        raise SystemExit(128 + signum)

    old_handlers = {sig: signal.signal(sig, _term) for sig in ENDING_SIGNALS}
    del INCOMPLETE_STOPS[:], DEVICES_OPENED[:]
    INTERRUPTS.install()  # Ctrl-C recorded as well as raised (python -m installed it before the imports)
    try:
        INTERRUPTS.check()  # one that arrived during the imports and was lost
        code = cmd_eval(args, eval_options) if args.command == "eval" else COMMANDS[args.command](args)
        if INTERRUPTS.pending:  # its KeyboardInterrupt was lost after the device had stopped
            print("interrupted (Ctrl-C): the command had stopped the device; see events.jsonl", file=sys.stderr)
            code = 130
        return _unless_the_stop_failed(code, args)
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except ValueError as err:  # a damaged or foreign checkpoint or run.json (CheckpointError is one)
        print(f"error: {one_line(err)}", file=sys.stderr)
        return _unless_the_stop_failed(2, args)
    except KeyboardInterrupt:
        if INCOMPLETE_STOPS:
            return _unless_the_stop_failed(130, args)
        if not DEVICES_OPENED:
            print("interrupted before the device was opened: nothing was driven", file=sys.stderr)
            return 130
        print(
            "interrupted: the stop sequence ran (0 V, amplifier disabled, device closed; each step "
            "and any failure in events.jsonl)",
            file=sys.stderr,
        )
        return 130
    except (HardwareFault, OSError) as err:  # the device is stopped: Device's exit ran the sequence
        if INCOMPLETE_STOPS:
            return _unless_the_stop_failed(1, args)
        if not DEVICES_OPENED:  # the open failed (unplugged, wrong id, hung), a full disk before the start
            print(
                f"error: {type(err).__name__}: {one_line(err)}; no device was opened, nothing was driven",
                file=sys.stderr,
            )
            return 1
        print(
            f"stopped safely after a fault: {type(err).__name__}: {one_line(err)} (see events.jsonl)", file=sys.stderr
        )
        return 1
    finally:
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)
        INTERRUPTS.uninstall()  # in-process callers get their handler back (python -m keeps ours)


ENDING_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGHUP", "SIGQUIT") if hasattr(signal, name))
"""The catchable signals besides SIGINT that end the process by default: each runs the safe stop
and ends the command with 128 + its number (a closed terminal sends SIGHUP, a dropped ssh session
too; SIGHUP and SIGQUIT used to kill the process with the amplifier on and the last voltage held)."""
EXIT_STOP_FAILED = 4


def _unless_the_stop_failed(code: int, args) -> int:
    """``code``, unless a safe stop of this command could not complete: then one line with the
    truth and :data:`EXIT_STOP_FAILED`."""
    if not INCOMPLETE_STOPS:
        return code
    failed = sorted({step for stop in INCOMPLETE_STOPS for step in stop})
    print(
        f"error: the stop could not complete (failed: {', '.join(failed)}): the drive may still be on; only the "
        f"HIL watchdog ({getattr(args, 'watchdog_s', '?')} s) cuts it now: check the device before anything else "
        f"(details in events.jsonl)",
        file=sys.stderr,
    )
    return EXIT_STOP_FAILED


COMMANDS = {"eval": cmd_eval, "train": cmd_train, "check": cmd_check, "excite": excite.cmd_excite}
"""Subcommand name -> function(args) -> exit code (a new subcommand adds itself here and in
:func:`build_parser`)."""
