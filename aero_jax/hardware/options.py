"""What every device subcommand shares: its options, their checks, the device they build.

:func:`add_device_arguments` adds the ``device`` and ``sim backend`` argument groups;
:func:`validate_args` checks them before a file is written or JAX does any work;
:func:`safety_from_args`, :func:`faults_from_args`, :func:`build_device` and
:func:`log_fault_from_args` turn them into the objects a run needs. Every bad input is a
:class:`UsageError` (one line naming the argument; the command line prints it and exits
with 2). :mod:`aero_jax.hardware.cli` and :mod:`aero_jax.hardware.excite` both build on it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import typing
from collections.abc import Mapping
from pathlib import Path

from aero_jax.hardware.logs import DiskFull
from aero_jax.hardware.quanser import QuanserBackend, import_hil
from aero_jax.hardware.realtime import FakeClock, RealClock
from aero_jax.hardware.safety import ABSOLUTE_MAX_VOLTAGE, QUANSER_RECOMMENDED_VOLTAGE, SafetyConfig
from aero_jax.hardware.sim import DEFAULT_FAULT_READ, FAULT_NAMES, Faults, SimBackend, SimConfig, parse_faults
from aero_jax.store.references import CHECKOUT, resolve_reference
from aero_jax.task.plant import Aero2Params


class UsageError(Exception):
    """Bad input: ``main`` prints the one-line message and exits with 2."""


def one_line(err: BaseException) -> str:
    """``err``'s message on one line (its type's name if it has none)."""
    text = str(err).strip() or type(err).__name__
    return " ".join(text.split())


def parse_kv(text: str):
    """``KEY=VALUE`` -> ``(key, value)``, the value read as JSON where it is JSON (argparse type)."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        value = json.loads(v)
    except json.JSONDecodeError:
        value = v
    return k.strip(), value


_SAFETY = SafetyConfig()
_SIM = SimConfig()
"""The defaults of the options: the dataclasses' own (one source, issue 34)."""


def _deg(rad: float) -> float:
    return round(math.degrees(rad), 9)


def add_field_arguments(group, defaults, helps: dict[str, str], flags: Mapping[str, str] | None = None) -> None:
    """One option per ``field: help`` of ``helps``, in that order: ``flags[field]`` (default
    ``--field-name``), of the field's annotated type, defaulting to the field's value in
    ``defaults`` (a dataclass instance: the command line states no default of its own). The
    device's options and ``python -m aero_jax.identify``'s fit options are built by it."""
    types = typing.get_type_hints(type(defaults))
    for field, text in helps.items():
        flag = (flags or {}).get(field, "--" + field.replace("_", "-"))
        group.add_argument(flag, type=types[field], default=getattr(defaults, field), help=text)


def add_device_arguments(p: argparse.ArgumentParser) -> None:
    """The ``device`` and ``sim backend`` groups and ``--log-level`` (every subcommand has them);
    every default is that of :class:`SafetyConfig` or :class:`SimConfig`."""
    g = p.add_argument_group("device")
    g.add_argument("--backend", choices=("sim", "quanser"), required=True)
    g.add_argument(
        "--plant",
        type=Path,
        default=None,
        metavar="FILE.toml",
        help="plant overrides ([plant] table, e.g. from python -m aero_jax.identify) for the "
        "model: the sim twin's plant and the in-simulation evaluations",
    )
    g.add_argument("--no-realtime", action="store_true", help="sim only: a fake clock, as fast as the CPU allows")
    g.add_argument(
        "--max-voltage",
        type=float,
        default=None,
        help=f"voltage limit [V] (<= {ABSOLUTE_MAX_VOLTAGE:g}); default {ABSOLUTE_MAX_VOLTAGE:g} on "
        f"sim, {QUANSER_RECOMMENDED_VOLTAGE:g} (Quanser's recommendation) on quanser",
    )
    g.add_argument(
        "--safety-pitch-deg",
        type=float,
        default=_deg(_SAFETY.pitch_limit),
        help="|pitch| at which the loop writes 0 V and ends the episode [deg]; keep it below the mechanical stop",
    )
    g.add_argument(
        "--safety-stop",
        choices=("terminate", "truncate"),
        default=_SAFETY.stop_mode,
        help="how the learner sees a safety stop (SafetyConfig.stop_mode)",
    )
    add_field_arguments(
        g,
        _SAFETY,
        {
            "stop_cap": "termination scaling cap at a safety stop [steps] (1/(1-gamma)); inf: the formulation's own",
            "max_overruns": "overruns allowed per rollout/evaluation",
            "watchdog_timeout": "HIL watchdog timeout [s]",
            "stuck_steps": "periods of an unchanged reading under a varying drive = stuck sensor (0: off)",
            "stuck_fast_steps": "the fast stuck-sensor check: an unchanged reading while the mean drive of the last N "
            "periods moved by >= 3 V from the first N of the run, to >= 3 V (0: off)",
            "model_check_steps": "the model check: a reading within one count for N periods where no plant near the "
            "model rests under the applied drive (a sensor frozen under a constant drive, a wrong zero) (0: off)",
            "model_check_factor": "... the unit's thrust and gravity torque may each differ from the model's by this "
            "factor (> 1; with an identified --plant it can be tighter)",
            "model_check_volts": "... and its drive may lose this much to a motor dead band [V]",
        },
        SAFETY_FLAGS,
    )
    g.add_argument(
        "--zero-tol-deg",
        type=float,
        default=_deg(_SAFETY.zero_tol),
        help="start-up: the beam at rest at 0 V must read within this of its zeroed rest pitch (0) "
        "[deg], else the zero is refused before any drive (0: no check)",
    )
    add_field_arguments(
        g,
        _SAFETY,
        {
            "max_settle_timeouts": "settle timeouts in a row (60 s each at 0 V) that end the run (0: no limit)",
            "max_quick_stops": "safety stops in a row, each within 3 periods of its episode's start, that end the "
            "run (0: no limit)",
        },
    )
    g.add_argument("--board-id", default="0", help='quanser board identifier ("0"; QLabs: "0@tcpip://localhost:18950")')
    g.add_argument(
        "--pitch-sign",
        type=float,
        default=1.0,
        choices=(1.0, -1.0),
        help="quanser: -1 if positive voltage lowers the encoder pitch (see `check`)",
    )
    g.add_argument(
        "--amp-fault-inputs",
        default="0,1",
        metavar="CH,CH|none",
        help="quanser: digital inputs read back as the amplifier fault flags (1 = fault); 'none' to skip the read-back",
    )
    g.add_argument(
        "--watchdog-states",
        choices=("required", "card-default"),
        default="required",
        help="quanser: 'required' (default) refuses to run when the card will not take the watchdog's "
        "expiration states (0 V, amplifiers off); 'card-default' runs with the card's own expiry "
        "behaviour (see docs/hardware.md)",
    )
    g.add_argument(
        "--call-timeout-s",
        type=float,
        default=None,
        help=f"deadline of one backend call [s] (default {_SAFETY.call_timeout_s:g}; 0: none): a device "
        f"that stops "
        "answering becomes a fault",
    )
    s = p.add_argument_group("sim backend (the hardware twin)")
    s.add_argument(
        "--sensor-noise-deg", type=float, default=_deg(_SIM.sensor_noise_std), help="encoder noise std [deg]"
    )
    s.add_argument("--no-quantize", action="store_true", help="report the exact angle, not encoder counts")
    s.add_argument("--latency-s", type=float, default=_SIM.latency_s, help="actuation dead time [s] (k steps: k*0.1)")
    s.add_argument(
        "--mismatch",
        type=parse_kv,
        nargs="*",
        default=[],
        metavar="FIELD=FACTOR",
        help="multiply Aero2Params fields of the twin, e.g. Jp=1.1 Dp=0.8",
    )
    s.add_argument("--sim-seed", type=int, default=_SIM.seed, help="seed of the twin's sensor noise (>= 0)")
    s.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="NAME[@READ]",
        help=f"inject a fault into the twin at read READ (default {DEFAULT_FAULT_READ}; one read per 0.1 s), "
        f"repeatable (each fault once); NAME: {', '.join(FAULT_NAMES)}",
    )
    p.add_argument("--log-level", default="INFO")


SAFETY_FLAGS = {
    "max_voltage": "--max-voltage",
    "pitch_limit": "--safety-pitch-deg",
    "stop_mode": "--safety-stop",
    "stop_cap": "--stop-cap",
    "max_overruns": "--max-overruns",
    "watchdog_timeout": "--watchdog-s",
    "stuck_steps": "--stuck-steps",
    "stuck_fast_steps": "--stuck-fast-steps",
    "model_check_steps": "--model-check-steps",
    "model_check_factor": "--model-check-factor",
    "model_check_volts": "--model-check-volts",
    "zero_tol": "--zero-tol-deg",
    "max_settle_timeouts": "--max-settle-timeouts",
    "max_quick_stops": "--max-quick-stops",
    "call_timeout_s": "--call-timeout-s",
}
"""The option that sets each :class:`SafetyConfig` field (the others have none)."""
BACKEND_FLAGS = {
    "name": "--backend",
    "sensor_noise_deg": "--sensor-noise-deg",
    "quantize": "--no-quantize",
    "latency_s": "--latency-s",
    "mismatch": "--mismatch",
    "seed": "--sim-seed",
    "board_id": "--board-id",
    "watchdog_s": "--watchdog-s",
    "pitch_sign": "--pitch-sign",
    "amp_fault_inputs": "--amp-fault-inputs",
    "watchdog_states": "--watchdog-states",
}
"""The option behind each field of the backend record (:func:`build_device`'s ``info``)."""


def safety_from_args(args) -> SafetyConfig:
    """The :class:`SafetyConfig` of the ``device`` options (UsageError if a value is bad)."""
    vmax = args.max_voltage
    if vmax is None:
        vmax = QUANSER_RECOMMENDED_VOLTAGE if args.backend == "quanser" else ABSOLUTE_MAX_VOLTAGE
    extra = {} if args.call_timeout_s is None else {"call_timeout_s": args.call_timeout_s}
    try:
        return SafetyConfig(
            max_voltage=vmax,
            pitch_limit=math.radians(args.safety_pitch_deg),
            stop_mode=args.safety_stop,
            stop_cap=args.stop_cap,
            max_overruns=args.max_overruns,
            watchdog_timeout=args.watchdog_s,
            stuck_steps=args.stuck_steps,
            stuck_fast_steps=args.stuck_fast_steps,
            model_check_steps=args.model_check_steps,
            model_check_factor=args.model_check_factor,
            model_check_volts=args.model_check_volts,
            zero_tol=math.radians(args.zero_tol_deg),
            max_settle_timeouts=args.max_settle_timeouts,
            max_quick_stops=args.max_quick_stops,
            **extra,
        )
    except ValueError as err:
        raise UsageError(one_line(err)) from None


def faults_from_args(args) -> Faults:
    """The twin's :class:`~aero_jax.hardware.sim.Faults` from ``--fault`` (UsageError if bad)."""
    try:
        faults = parse_faults(args.fault)
    except ValueError as err:
        raise UsageError(one_line(err)) from None
    if faults.log_fail_at is not None and getattr(args, "command", None) == "check":
        raise UsageError(
            "--fault logfail: `check` keeps no log files (nothing to fail); rehearse it with eval, train or excite"
        )
    return faults


def _amp_inputs(text: str) -> tuple:
    """The channels of ``--amp-fault-inputs`` (``()`` for ``none``; UsageError if bad)."""
    if str(text).strip().lower() in ("none", ""):
        return ()
    try:
        chans = tuple(int(c) for c in str(text).split(","))
    except ValueError:
        chans = (-1,)
    if any(c < 0 for c in chans):
        raise UsageError(f"--amp-fault-inputs: expected comma-separated channel numbers >= 0 or 'none', got {text!r}")
    return chans


NUMERIC_RANGES = {
    # flag: (lowest, highest, whether the lowest is allowed); every value must also be finite
    "max_voltage": (0.0, ABSOLUTE_MAX_VOLTAGE, False),
    "safety_pitch_deg": (0.0, 90.0, False),
    "stop_cap": (1.0, math.inf, True),
    "watchdog_s": (0.0, 10.0, False),
    "call_timeout_s": (0.0, 600.0, True),
    "sensor_noise_deg": (0.0, 10.0, True),
    "latency_s": (0.0, 1.0, True),
    "max_overruns": (0, 10**6, True),
    "stuck_steps": (0, 10**6, True),
    "steps": (1, 10**9, True),
    "stuck_fast_steps": (0, 10**6, True),
    "model_check_steps": (0, 10**6, True),
    "model_check_factor": (1.0, 100.0, False),
    "model_check_volts": (0.0, ABSOLUTE_MAX_VOLTAGE, True),
    "zero_tol_deg": (0.0, 90.0, True),
    "max_settle_timeouts": (0, 10**6, True),
    "max_quick_stops": (0, 10**6, True),
    "sim_seed": (0, 2**32 - 1, True),
    "train_seed": (0, 2**31 - 1, True),
    "excite_seed": (0, 2**32 - 1, True),
    # PPO's sizes: a rollout of 10^6 periods is 28 h on the device; bigger ones ran out of memory or
    # overflowed int32 in the update after the device had driven (issue 38)
    "n_steps": (1, 10**6, True),
    "batch_size": (1, 10**6, True),
    "n_epochs": (1, 10**4, True),
    "eval_freq": (1, 10**9, True),
}
UNBOUNDED = {"stop_cap"}
"""Options whose highest value is inf itself (``--stop-cap inf``: the formulation's own cap)."""
PRBS_MAX_VOLTS = 12.0
"""``excite --prbs-v``'s highest value [V] (the excitation around the PID's drive)."""
CHECK_RANGES = {"volts": (-ABSOLUTE_MAX_VOLTAGE, ABSOLUTE_MAX_VOLTAGE, True), "seconds": (0.5, 60.0, True)}
EXCITE_RANGES = {
    "seconds": (0.0, 4 * 3600.0, False),
    "segment_s": (0.0, 600.0, False),
    "prbs_v": (0.0, PRBS_MAX_VOLTS, True),
}
"""The valid values of the numeric options every subcommand has (a NaN passed every ``<= 0`` check:
the twin's watchdog was silently off); ``CHECK_RANGES`` and ``EXCITE_RANGES`` those of one subcommand
(``check --seconds`` needs at least 5 samples to decide the pitch's sign)."""
CHECK_MIN_VOLTS = 1.0
"""``check --volts``: below this the beam may not move past the encoder's resolution (0 V 'decided' +1)."""


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line (``error: ...``, exit 2), not argparse's
    25 lines of usage; ``--help`` still prints the usage."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message}\n")


def _check_ranges(args) -> None:
    command = getattr(args, "command", None)
    ranges = {
        **NUMERIC_RANGES,
        **(CHECK_RANGES if command == "check" else EXCITE_RANGES if command == "excite" else {}),
    }
    for name, (lo, hi, lo_ok) in ranges.items():
        value = getattr(args, name, None)
        if value is None:
            continue
        flag = "--" + name.replace("_", "-")
        above = value >= lo if lo_ok else value > lo
        finite = math.isfinite(value) or (name in UNBOUNDED and value == math.inf)
        if not (finite and above and value <= hi):
            what = "a number" if name in UNBOUNDED else "an integer" if isinstance(lo, int) else "a finite number"
            raise UsageError(f"{flag} {value}: must be {what} in {'[' if lo_ok else '('}{lo:g}, {hi:g}]")
    volts = getattr(args, "volts", None) if command == "check" else None
    if volts is not None and abs(volts) < CHECK_MIN_VOLTS:
        raise UsageError(
            f"--volts {volts}: |V| must be at least {CHECK_MIN_VOLTS:g} to move the beam and decide the pitch's sign"
        )
    plant_fields = sorted(f.name for f in dataclasses.fields(Aero2Params))
    for field, factor in getattr(args, "mismatch", None) or []:
        if field not in plant_fields:
            raise UsageError(f"--mismatch {field}=...: unknown plant field; valid fields: {', '.join(plant_fields)}")
        if not (
            isinstance(factor, (int, float)) and not isinstance(factor, bool) and math.isfinite(factor) and factor > 0
        ):
            raise UsageError(
                f"--mismatch {field}={factor!r}: the factor must be a finite number > 0 "
                f"(it multiplies the plant's {field})"
            )


def _check_out_dir(out) -> None:
    """``--out`` must be a directory this process can write, or a path it can create one at
    (a read-only or dangling one failed with exit 1 once the device had been built)."""
    path = Path(out)
    if path.is_symlink() and not path.exists():
        raise UsageError(
            f"--out {out}: a symbolic link to nothing ({os.readlink(path)}); remove it or choose another directory"
        )
    if path.exists():
        if not path.is_dir():
            raise UsageError(f"--out {out}: exists and is not a directory; choose a directory path")
        if not os.access(path, os.W_OK | os.X_OK):
            raise UsageError(f"--out {out}: the directory is not writable by this user; choose another")
        return
    parent = path.absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"--out {out}: cannot be created ({parent} is not a writable directory); choose another")


def validate_args(args) -> None:
    """Everything that can be checked before a file is written or JAX does any work: one
    :class:`UsageError` per problem, naming the argument, the value and the valid choices."""
    _check_ranges(args)
    if args.no_realtime and args.backend != "sim":
        raise UsageError("--no-realtime is for the sim backend only: the real Aero 2 runs in real time")
    if args.fault and args.backend != "sim":
        raise UsageError(
            f"--fault is for the sim backend only (got --backend {args.backend}): faults are rehearsed on the twin"
        )
    faults_from_args(args)
    _amp_inputs(args.amp_fault_inputs)
    safety_from_args(args)
    if getattr(args, "steps", 1) is not None and getattr(args, "steps", 1) <= 0:
        raise UsageError(f"--steps must be a positive number of training steps, got {args.steps}")
    out = getattr(args, "out", None)
    if out is not None:
        _check_out_dir(out)
    policy = getattr(args, "policy", None)
    if policy is not None:
        args.policy = str(resolve_reference(policy))
        if not Path(args.policy).is_dir():
            raise UsageError(
                f"--policy {policy}: no such directory here ({Path.cwd()}) nor in the aero_jax "
                f"checkout ({CHECKOUT}) (a sweep output with policies.json, or a hardware run with run.json)"
            )
    if args.backend == "quanser":
        try:
            import_hil()
        except ImportError as err:
            raise UsageError(f"--backend quanser: {one_line(err)}") from None


def build_device(args, plant_params):
    """``(backend, clock, info)`` from the command line; ``info`` is what the run records."""
    if args.no_realtime and args.backend != "sim":
        raise UsageError("--no-realtime is for the sim backend only: the real Aero 2 runs in real time")
    clock = FakeClock() if args.no_realtime else RealClock()
    if args.backend == "sim":
        faults = faults_from_args(args)
        try:
            cfg = SimConfig(
                sensor_noise_std=math.radians(args.sensor_noise_deg),
                quantize=not args.no_quantize,
                latency_s=args.latency_s,
                mismatch=dict(args.mismatch),
                seed=args.sim_seed,
                watchdog_timeout=args.watchdog_s,
                faults=faults,
            )
            backend = SimBackend(plant_params, clock, cfg)
        except ValueError as err:
            raise UsageError(one_line(err)) from None
        info = {
            "name": "sim",
            "realtime": not args.no_realtime,
            "sensor_noise_deg": args.sensor_noise_deg,
            "quantize": cfg.quantize,
            "latency_s": cfg.latency_s,
            "mismatch": cfg.mismatch,
            "seed": cfg.seed,
            "faults": list(args.fault),
        }
        return backend, clock, info
    info = {
        "name": "quanser",
        "board_id": args.board_id,
        "watchdog_s": args.watchdog_s,
        "pitch_sign": args.pitch_sign,
        "amp_fault_inputs": list(_amp_inputs(args.amp_fault_inputs)),
        "watchdog_states": args.watchdog_states,
    }
    return (
        QuanserBackend(
            board_id=args.board_id,
            watchdog_timeout=args.watchdog_s,
            pitch_sign=args.pitch_sign,
            amp_fault_inputs=_amp_inputs(args.amp_fault_inputs),
            require_expiration_states=args.watchdog_states == "required",
        ),
        clock,
        info,
    )


def log_fault_from_args(args) -> DiskFull | None:
    """A :class:`~aero_jax.hardware.logs.DiskFull` for ``--fault logfail@N``, else None."""
    at = faults_from_args(args).log_fail_at if args.backend == "sim" else None
    return None if at is None else DiskFull(at)
