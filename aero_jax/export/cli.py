"""``python -m aero_jax.export DIR [--arm A] [--seed S] --format onnx|c|npz --out F [--force] [--name NAME]``.

Writes the trained policy of run (A, S) of the sweep output DIR (its ``policies.json``) as
the whole deployed map from the raw observation (theta [rad], theta - theta_prev [rad per
0.1 s], r [rad]) to the clipped voltage [V]:

  onnx  F.onnx          input "obs" [N, 3], output "volts" [N, 1] (float32, opset 13)
  c     F.h, F.c        int NAME(const float obs[3], float *volts); C99, constant weights
  npz   F.npz, F.json   the weights and scalings, and their JSON description

--arm may be left out when DIR has one arm; --seed defaults to 0. An existing output is
refused unless --force. See docs/export.md for using each format (Python, MATLAB/Simulink,
QUARC, a microcontroller).

Exit codes: 0 written; 2 bad input (one line naming the argument or file and the problem: an
``--out`` that cannot be written included); 1 a write that failed (a full disk), one line.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

from aero_jax.export.formats import DEFAULT_NAME, FORMATS, outputs

PROG = "python -m aero_jax.export"


class UsageError(ValueError):
    """Bad input: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage block
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", metavar="DIR", help="a sweep's output directory (holding policies.json)")
    p.add_argument("--arm", help="the arm (default: the only one)")
    p.add_argument("--seed", type=int, default=0, help="the seed (default 0)")
    p.add_argument("--format", required=True, choices=FORMATS, help="onnx, c or npz")
    p.add_argument(
        "--out",
        required=True,
        metavar="F",
        help="output path: F.onnx; F.h and F.c; F.npz and F.json (the suffix may be given)",
    )
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--name", default=DEFAULT_NAME, help=f"the C function's name (--format c; default {DEFAULT_NAME})")
    return p


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


def _load(path: Path, arm: str | None, seed: int):
    from aero_jax.learner import policy_files  # orbax: imported only when needed

    if not path.exists():
        raise UsageError(f"{path}: no such directory")
    if not path.is_dir():
        raise UsageError(f"{path}: not a directory; give a sweep's output directory")
    if not (path / policy_files.POLICIES_INDEX).is_file():
        if (path / "run.json").is_file():
            raise UsageError(
                f"{path}: a hardware run; export reads a sweep's output directory ({policy_files.POLICIES_INDEX})"
            )
        raise UsageError(f"{path}: no {policy_files.POLICIES_INDEX}; is this a sweep output directory?")
    try:
        index = policy_files.read_policies_index(path)
        if arm is None:
            if len(index["arms"]) != 1:
                raise UsageError(
                    f"{path}: pick the run with --arm (one of: {', '.join(index['arms'])}) "
                    f"and --seed (0..{index['seeds'] - 1})"
                )
            arm = index["arms"][0]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            policy = policy_files.load_policy(path, arm, seed)
    except UsageError:
        raise
    except (OSError, ValueError) as err:  # unknown arm or seed; CheckpointError is a ValueError
        raise UsageError(_one_line(err)) from None
    for w in caught:
        print(f"warning: {_one_line(w.message)}", file=sys.stderr)
    spec = index["specs"][arm]
    source = {"dir": str(path), "preset": spec["preset"], "overrides": spec.get("overrides", {})}
    return policy, source


def _check_writable(out, targets: list[Path]) -> None:
    """``--out``'s folder exists or can be made, and a file can be written there (``/proc/x``,
    ``existing.onnx/sub`` are refused in one line, not a traceback after the load)."""
    import tempfile

    folder = targets[0].parent
    ancestor = folder
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise UsageError(f"--out {out}: {ancestor} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".probe."):
            pass
    except OSError as err:
        raise UsageError(f"--out {out}: cannot write in {folder} ({err.strerror or err})") from None


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
        if not args.out.strip() or args.out.endswith(("/", os.sep)) or Path(args.out).is_dir():
            # Path("dir/") is Path("dir"): the files once went to dir.onnx beside it, exit 0
            raise UsageError(f"--out {args.out!r}: name the file to write (e.g. --out DIR/policy), not a folder")
        targets = outputs(args.format, args.out)
        for t in targets:
            if t.is_dir():
                raise UsageError(f"--out {args.out}: {t} is a directory; name the file to write")
            if t.exists() and not args.force:
                raise UsageError(f"--out {args.out}: {t} exists; pass --force to overwrite")
        if args.format == "onnx":
            try:
                import onnx  # noqa: F401
            except ImportError:
                raise UsageError("--format onnx needs the onnx package: pip install 'aero_jax[export]'") from None
        if args.format == "c":
            from aero_jax.export.formats import _C_IDENT

            if not _C_IDENT.match(args.name):
                raise UsageError(
                    f"--name {args.name!r}: not a C identifier (letters, digits and _, not starting with a digit)"
                )
        policy, source = _load(Path(args.dir), args.arm, args.seed)
        _check_writable(args.out, targets)
    except UsageError as err:
        print(f"{PROG}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    from aero_jax.export.formats import write

    try:
        written = write(policy, args.format, args.out, source, args.name)
    except OSError as err:  # a full disk, a folder gone: one line (the writes are atomic: no half file)
        print(
            f"{PROG}: error: --out {args.out}: the write failed ({err.strerror or err}: {err.filename})",
            file=sys.stderr,
        )
        return 1
    m = policy.deployed
    shape = "-".join(str(d) for d in [3] + [k.shape[1] for k, _ in m.layers])
    print(
        f"wrote {', '.join(map(str, written))}: {policy.arm} seed {policy.seed} of {args.dir}, "
        f"{shape} tanh MLP, observation scaling {'on' if m.normalize_observation else 'off'}, "
        f"volts = clip(mean, +-{float(m.action_bound):g}) x {float(m.action_gain):g} in +-{m.max_voltage:g} V"
    )
    return 0
