"""``aero-jax COMMAND ...``: every command of the package behind one console script.

    aero-jax sweep ablations            # = python -m aero_jax.sweep ablations
    aero-jax hardware eval --backend sim --policy results/reference/ablations --arm new_setting --seed 0
    aero-jax export results/reference/ablations --arm new_setting+action_penalty --seed 0 --format onnx --out p.onnx

Each command is its module's ``main`` with the rest of the command line; ``python -m`` works as
before. The modules are imported when their command runs (``aero-jax --help`` starts no JAX).
Reached through ``aero-jax``, a command's help and errors name it ``aero-jax NAME`` (not the
``python -m aero_jax...`` its parser was built with) and show its docstring's RST literals
(double backticks) as plain text.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import re
import sys

COMMANDS = {
    "sweep": ("aero_jax.sweep.cli", "a study of arms x seeds in one compiled program"),
    "peek": ("aero_jax.analysis.peek", "the curves and evaluations so far of a running study"),
    "compare": ("aero_jax.analysis.compare", "two runs of the same arms with the paper's z"),
    "agreement": ("aero_jax.analysis.agreement", "a study's Table 2 pattern against the paper's, cell by cell"),
    "seed-stability": ("aero_jax.analysis.seed_stability", "how often k-seed subsets of a study give each arrow"),
    "budget": ("aero_jax.analysis.budget", "what a search front's rerun gives per voltage budget"),
    "startup": ("aero_jax.analysis.startup", "a search's random start-up trials as a designed experiment"),
    "rerender": ("aero_jax.analysis.rerender", "a finished study's tables again, from its files"),
    "upgrade": ("aero_jax.analysis.upgrade", "outputs of an older aero_jax in today's format"),
    "paper": ("aero_jax.analysis.paper", "the paper's Table 2 beside ours"),
    "robustness-map": ("aero_jax.analysis.robustness_map", "a study's final policies on a grid of plants"),
    "export": ("aero_jax.export.cli", "a trained policy as ONNX, C99 or npz"),
    "video": ("aero_jax.tools.video", "a GIF of a trained policy on the 80 s profile"),
    "tune": ("aero_jax.tune.cli", "a hyperparameter search, each batch of trials x seeds one program"),
    "hardware": ("aero_jax.hardware.cli", "check, evaluate, train or excite the Aero 2 (or its twin)"),
    "identify": ("aero_jax.identify.cli", "a unit's plant constants from excitation logs"),
    "bench": ("aero_jax.tools.bench", "throughput against rejax and SB3"),
    "crosscheck": ("aero_jax.tools.crosscheck", "SB3's PPO against ours, side by side"),
    "classical": ("aero_jax.tools.classical", "the model-based LQI reference"),
}


def usage() -> str:
    width = max(map(len, COMMANDS))
    rows = "\n".join(f"  {name:<{width}}  {what}" for name, (_, what) in COMMANDS.items())
    return f"usage: aero-jax COMMAND [ARGS ...]   (aero-jax COMMAND --help for its options)\n\ncommands:\n{rows}\n"


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage(), end="")
        return 0
    if args[0] == "--version":
        from aero_jax import __version__

        print(f"aero-jax {__version__}")
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"error: unknown command {name!r}; valid commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    sys.argv = [f"aero-jax {name}", *rest]  # what the command's argparse names itself after
    with _parsers_named(f"aero-jax {name}"):
        code = module.main(rest)
    return code if isinstance(code, int) else 0


_PYTHON_M = re.compile(r"python -m aero_jax(\.[A-Za-z_][\w.]*)?")


def plain_help(text: str, prog: str | None = None) -> str:
    """``text`` with RST literals (double backticks) as plain text and, given ``prog``, every
    ``python -m aero_jax...`` named ``prog`` (the command line a user typed)."""
    text = text.replace("``", "")
    return _PYTHON_M.sub(prog, text) if prog else text


@contextlib.contextmanager
def _parsers_named(prog: str):
    """While a command runs: every argparse parser it builds with a ``python -m aero_jax...``
    prog names itself ``prog`` (its subcommands follow, argparse builds their prog from it), and
    its help and usage text goes through :func:`plain_help`. The parsers are built inside the
    commands' modules, which ``python -m`` runs unchanged; one command runs per process, so the
    patch is undone when it returns."""
    init, fmt_help, fmt_usage = (
        argparse.ArgumentParser.__init__,
        argparse.ArgumentParser.format_help,
        argparse.ArgumentParser.format_usage,
    )

    def __init__(self, *args, **kwargs):
        init(self, *args, **kwargs)
        if self.prog and _PYTHON_M.match(self.prog):
            self.prog = _PYTHON_M.sub(prog, self.prog, count=1)

    argparse.ArgumentParser.__init__ = __init__
    argparse.ArgumentParser.format_help = lambda self: plain_help(fmt_help(self), prog)
    argparse.ArgumentParser.format_usage = lambda self: plain_help(fmt_usage(self), prog)
    try:
        yield
    finally:
        argparse.ArgumentParser.__init__ = init
        argparse.ArgumentParser.format_help = fmt_help
        argparse.ArgumentParser.format_usage = fmt_usage


if __name__ == "__main__":
    sys.exit(main())
