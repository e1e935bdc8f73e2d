"""``python -m aero_jax.identify DIR [DIR ...] --out FILE.toml [--fit NAME,...] [--plot]``.

Each DIR is a run directory with a ``transitions.csv`` (``python -m aero_jax.hardware excite``,
``train`` or ``eval``) or a log file itself. Writes FILE.toml (``[plant]``: the fitted fields;
``[identification]``: uncertainty, data, errors; use it as ``--plant FILE.toml``) and, with
``--plot``, ``FILE.png`` beside it. Prints a JSON summary.

Exit codes: 0 done; 2 bad input (one line naming the file or argument and the problem).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
from pathlib import Path

from aero_jax.config import ConfigError
from aero_jax.hardware.options import add_field_arguments
from aero_jax.identify.fit import DEFAULT_FIT, FitOptions
from aero_jax.identify.logs import LogError
from aero_jax.identify.model import fittable_fields
from aero_jax.identify.report import plot_fit, write_plant_toml
from aero_jax.identify.run import identify


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m aero_jax.identify", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("logs", nargs="+", metavar="DIR", help="run directories (transitions.csv) or log files")
    p.add_argument("--out", required=True, help="the plant file to write (FILE.toml)")
    p.add_argument(
        "--fit",
        default=",".join(DEFAULT_FIT),
        help=f"comma-separated fields (default {','.join(DEFAULT_FIT)}); any of: {', '.join(fittable_fields())}",
    )
    p.add_argument("--plot", action="store_true", help="also write FILE.png: measured vs simulated pitch")
    p.add_argument(
        "--latency",
        type=float,
        default=None,
        help="actuation latency [s] (default: as recorded in excite.json, fitted where unknown)",
    )
    add_field_arguments(
        p,
        FitOptions(),
        {
            "window_s": "window length [s]",
            "holdout_every": "hold out every N-th window for the errors (N >= 2)",
            "rel_std_limit": "relative std above which a field is not identifiable",
        },
    )
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        fields = [f.strip() for f in args.fit.split(",") if f.strip()]
        if not fields:
            raise ValueError("--fit: name at least one field")
        if len(set(fields)) != len(fields):
            raise ValueError(f"--fit: a field is named twice in {args.fit!r}")
        if not 1.0 <= args.window_s <= 10.0:
            raise ValueError(f"--window-s must be in [1, 10] s, got {args.window_s}")
        if args.holdout_every < 2:
            raise ValueError(f"--holdout-every must be >= 2, got {args.holdout_every}")
        if args.latency is not None and not 0.0 <= args.latency < 0.1:
            raise ValueError(f"--latency must be in [0, 0.1) s, got {args.latency}")
        out = Path(args.out)
        if out.suffix != ".toml":
            raise ValueError(f"--out {out}: the plant file must end in .toml")
        if out.is_dir():
            raise ValueError(f"--out {out}: is a directory; name the .toml file to write")
        options = dataclasses.replace(
            FitOptions(), window_s=args.window_s, holdout_every=args.holdout_every, rel_std_limit=args.rel_std_limit
        )
        report = identify(args.logs, fields, options=options, latency=args.latency)
    except (LogError, ConfigError, ValueError, FloatingPointError) as err:
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    command = "python -m aero_jax.identify " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    write_plant_toml(out, report, command)
    if args.plot:
        plot_fit(out.with_suffix(".png"), report)
    ident = report["identification"]
    print(
        json.dumps(
            {
                "out": str(out),
                "plant": report["plant"],
                "relative_std": ident["relative_std"],
                "not_identifiable": ident["not_identifiable"],
                "latency_s": ident["latency_s"],
                "error_deg": ident["error_deg"],
            }
        )
    )
    return 0
