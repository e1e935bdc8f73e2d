"""``python -m aero_jax.tools.twin_units STUDY``: a study's policies on the numpy twin as other units.

    python -m aero_jax.tools.twin_units results/reference/randomization --seeds 5
    python -m aero_jax.tools.twin_units DIR --unit "heavy=--mismatch Jp=1.2" --unit "banded=--plant dz.toml"

The closest thing to a new Aero 2 this project has: each final policy (arm x seed) runs the
80 s profile through ``python -m aero_jax.hardware eval --backend sim --no-realtime`` -- the
twin's sensor noise, encoder quantisation and latency, its own integrator -- once per *unit*, a
named set of the twin's flags (``NAME=FLAGS``). The default units are the identification's
twin (thrust x0.8, damping x1.5, centre of mass x1.3: ``results/reference/identification``) and
the same unit with a 1 V dead band. Writes ``STUDY/twin_units/`` (or ``--out``): ``table.md``,
``table.csv`` (per arm and unit: median, mean and worst deviation over the seeds, the seeds
under 4 deg, the median voltage), ``runs.json`` (every eval's metrics) and each eval's own
directory under ``evals/``. An eval that fails ends the command with its exit status.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from aero_jax.learner.policy_files import read_policies_index
from aero_jax.store import file_names, files
from aero_jax.task.evaluation import THRESHOLD_DEG

IDENTIFIED_TWIN = "--mismatch thrust_scale=0.8 Dp=1.5 Dm=1.3"
DEFAULT_UNITS = (f"identified_twin={IDENTIFIED_TWIN}", f"identified_twin+1V_band={IDENTIFIED_TWIN} --plant @dz1")
"""``@dz1`` is a plant file with ``dead_zone = 1.0`` that the command writes itself."""


def parse_unit(text: str, dz1: Path) -> tuple[str, list[str]]:
    name, sep, flags = text.partition("=")
    if not sep or not name.strip():
        raise ValueError(f"--unit {text!r}: expected NAME=FLAGS (flags of python -m aero_jax.hardware eval)")
    return name.strip(), [str(dz1) if f == "@dz1" else f for f in shlex.split(flags)]


def run_eval(study: Path, arm: str, seed: int, flags: list[str], out: Path) -> dict:
    """One twin evaluation; its ``eval_metrics.json`` (raises ``RuntimeError`` if it failed)."""
    cmd = [sys.executable, "-m", "aero_jax.hardware", "eval", "--backend", "sim", "--no-realtime",
           "--policy", str(study), "--arm", arm, "--seed", str(seed), "--out", str(out), "--log-level", "WARNING",
           *flags]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        tail = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise RuntimeError(f"{shlex.join(cmd)}: exit {done.returncode}: {tail}")
    return json.loads((out / "eval_metrics.json").read_text())


def table(rows: dict, arms: list[str], units: list[str]) -> list[dict]:
    """Per arm and unit: the statistics over the seeds."""
    out = []
    for arm in arms:
        for unit in units:
            dev = np.asarray([r["deviation_deg"] for r in rows[arm][unit]])
            volt = np.asarray([r["voltage"] for r in rows[arm][unit]])
            out.append({"arm": arm, "unit": unit, "seeds": len(dev), "median deviation (deg)": float(np.median(dev)),
                        "mean deviation (deg)": float(dev.mean()), "worst deviation (deg)": float(dev.max()),
                        "seeds < 4 deg": int((dev < THRESHOLD_DEG).sum()), "median voltage (V)": float(np.median(volt))})
    return out


def markdown(rows: list[dict]) -> str:
    lines = ["| arm | unit | median ° | mean ° | worst ° | seeds < 4° | median V |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['arm']} | {r['unit']} | {r['median deviation (deg)']:.2f} | {r['mean deviation (deg)']:.2f} | "
                     f"{r['worst deviation (deg)']:.2f} | {r['seeds < 4 deg']}/{r['seeds']} | {r['median voltage (V)']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.tools.twin_units", description=__doc__.split("\n")[0])
    p.add_argument("study", type=Path, help="a finished sweep's output directory")
    p.add_argument("--unit", action="append", metavar="NAME=FLAGS",
                   help="a unit: flags of python -m aero_jax.hardware eval (repeatable; default: the "
                        "identification's twin, with and without a 1 V dead band)")
    p.add_argument("--seeds", type=int, help="the first N seeds of every arm (default all)")
    p.add_argument("--arms", help="comma-separated subset of the study's arms")
    p.add_argument("--out", type=Path, help="output directory (default STUDY/twin_units)")
    args = p.parse_args(argv)
    try:
        index = read_policies_index(args.study)
        arms = args.arms.split(",") if args.arms else list(index["arms"])
        unknown = [a for a in arms if a not in index["arms"]]
        if unknown:
            raise ValueError(f"--arms: unknown arm(s) {', '.join(unknown)}; valid arms: {', '.join(index['arms'])}")
        seeds = range(min(args.seeds or index["seeds"], index["seeds"]))
        out = args.out or args.study / "twin_units"
        dz1 = Path(tempfile.mkdtemp()) / "dead_zone_1V.toml"
        dz1.write_text("[plant]\ndead_zone = 1.0\n")
        units = [parse_unit(u, dz1) for u in (args.unit or DEFAULT_UNITS)]
        rows = {a: {name: [] for name, _ in units} for a in arms}
        total, n = len(arms) * len(seeds) * len(units), 0
        for arm in arms:
            for name, flags in units:
                for s in seeds:
                    n += 1
                    m = run_eval(args.study, arm, s, flags, out / "evals" / f"{_safe(arm)}_{name}_seed{s}")
                    rows[arm][name].append({"seed": s, "deviation_deg": m["deviation_deg"], "voltage": m["voltage"],
                                            "crashed": m["crashed"]})
                    print(f"[twin_units] {n}/{total} {arm} on {name}, seed {s}: {m['deviation_deg']:.2f} deg",
                          file=sys.stderr, flush=True)
    except (ValueError, RuntimeError, FileNotFoundError) as err:
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2 if not isinstance(err, RuntimeError) else 1
    stats = table(rows, arms, [u for u, _ in units])
    files.atomic_write_text(out / "table.md", markdown(stats))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(stats[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(stats)
    files.atomic_write_text(out / "table.csv", buf.getvalue())
    declared = dict(t.split("=", 1) for t in (args.unit or DEFAULT_UNITS))
    files.atomic_write_json(out / "runs.json", {"units": declared, "runs": rows})
    print(markdown(stats), end="")
    return 0


def _safe(arm: str) -> str:
    return file_names.file_name(arm)  # the one rule an arm becomes a path by


if __name__ == "__main__":
    sys.exit(main())
