"""``python -m aero_jax.tools.video DIR [--arm A] [--seed S] --out F.gif [--stride K] [--force]``.

A GIF of one trained policy (run A, S of the sweep output DIR, or a directory written by
:func:`aero_jax.save`) on the paper's 80 s evaluation profile: the gymnasium adapter's frames
(``render_mode="rgb_array"``: the beam, its target and the applied voltage, :func:`aero_jax.gym.draw_frame`),
one per 0.1 s step, played in real time (every ``K``-th frame, each shown ``K`` x 0.1 s, with
``--stride K``). The episode is the evaluation's (:func:`aero_jax.task.evaluation.eval_params`:
from 0 deg, no random targets, 800 steps), driven by the policy's deterministic action (SB3's
``deterministic=True``). Pillow writes the GIF (matplotlib's own dependency).

--arm may be left out when DIR has one arm; --seed defaults to 0. An existing F is refused
unless --force. Exit codes: 0 written; 2 bad input (one line naming the argument or file).
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

PROG = "python -m aero_jax.tools.video"


class _UsageError(ValueError):
    """Bad input: one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage block
        raise _UsageError(message)


def frames(policy, stride: int = 1) -> tuple[list[np.ndarray], dict]:
    """Every ``stride``-th frame ``[320, 320, 3]`` uint8 of ``policy`` (a
    :class:`aero_jax.learner.policy_files.LoadedPolicy`) on its evaluation environment, the
    first after the reset, and the episode's ``{"steps", "mean_deviation_deg",
    "mean_abs_voltage"}`` (the evaluation's metrics while the pitch stays in range)."""
    from aero_jax.gym import Aero2PitchEnv

    env = Aero2PitchEnv(params=policy.env_params, render_mode="rgb_array")
    scale = policy.deployed.obs_scale  # the env observes scaled; the policy takes raw (policy_files)
    obs, _ = env.reset(seed=0)
    out, dev, volt, t, done = [env.render()], [], [], 0, False
    while not done:
        action, _ = policy.predict(obs * scale, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        done, t = terminated or truncated, t + 1
        dev.append(info["deviation"])
        volt.append(abs(info["voltage"]))
        if t % stride == 0:
            out.append(env.render())
    env.close()
    return out, {
        "steps": t,
        "mean_deviation_deg": float(np.rad2deg(np.mean(dev))),
        "mean_abs_voltage": float(np.mean(volt)),
    }


def _gif_bytes(images: list[np.ndarray], frame_s: float) -> bytes:
    """``images`` as an endlessly looping GIF, each shown ``frame_s`` seconds."""
    from PIL import Image

    pics = [Image.fromarray(np.asarray(im, np.uint8)) for im in images]
    buf = io.BytesIO()
    pics[0].save(
        buf, format="GIF", save_all=True, append_images=pics[1:], duration=round(1000 * frame_s), loop=0, optimize=False
    )
    return buf.getvalue()


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description=__doc__.split("\n\n")[1].replace("\n", " "))
    p.add_argument("dir", type=Path, metavar="DIR", help="a sweep's output directory (holding policies.json)")
    p.add_argument("--arm", help="the arm (default: the only one)")
    p.add_argument("--seed", type=int, default=0, help="the seed (default 0)")
    p.add_argument("--out", type=Path, required=True, metavar="F.gif", help="the GIF to write")
    p.add_argument(
        "--stride",
        type=int,
        default=1,
        metavar="K",
        help="keep every K-th frame, each shown K x 0.1 s (default 1: 801 frames)",
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing F")
    return p


def _load(path: Path, arm: str | None, seed: int):
    from aero_jax.learner import policy_files

    if not (path / policy_files.POLICIES_INDEX).is_file():
        raise _UsageError(f"{path}: no {policy_files.POLICIES_INDEX}; give a sweep's output directory")
    try:
        index = policy_files.read_policies_index(path)
        if arm is None:
            if len(index["arms"]) != 1:
                raise _UsageError(
                    f"{path}: pick the run with --arm (one of: {', '.join(index['arms'])}) "
                    f"and --seed (0..{index['seeds'] - 1})"
                )
            arm = index["arms"][0]
        return policy_files.load_policy(path, arm, seed)
    except _UsageError:
        raise
    except (OSError, ValueError) as err:  # unknown arm or seed; CheckpointError is a ValueError
        raise _UsageError(" ".join(str(err).split())) from None


def main(argv=None) -> int:
    try:
        args = _parser().parse_args(argv)
        if args.stride < 1:
            raise _UsageError(f"--stride {args.stride}: must be a positive integer")
        if args.out.suffix.lower() != ".gif":
            raise _UsageError(f"--out {args.out}: name a .gif file")
        if args.out.is_dir():
            raise _UsageError(f"--out {args.out}: is a directory; name the file to write")
        if args.out.exists() and not args.force:
            raise _UsageError(f"--out {args.out}: exists; pass --force to overwrite")
        policy = _load(args.dir, args.arm, args.seed)
    except _UsageError as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    from aero_jax.store.files import atomic_write_bytes

    images, episode = frames(policy, args.stride)
    atomic_write_bytes(args.out, _gif_bytes(images, 0.1 * args.stride))
    print(
        f"wrote {args.out}: {policy.arm} seed {policy.seed} of {args.dir} (final policy) on the 80 s profile, "
        f"{len(images)} frames at {10 / args.stride:g} fps; {episode['mean_deviation_deg']:.2f}° mean deviation, "
        f"{episode['mean_abs_voltage']:.2f} V mean |V| over {episode['steps']} steps",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
