"""``python -m aero_jax.analysis.rerender DIR [DIR ...] [--check]``: a finished sweep's tables again.

    python -m aero_jax.analysis.rerender results/reference/ablations_dead_zone_1V
    python -m aero_jax.analysis.rerender --check results/reference/ablations results/reference/robustness

Rewrites ``table.csv``, ``table.md`` and ``table.tex`` of each finished sweep directory from its
``metrics.npz`` and ``manifest.json`` with this version's report code, without training: after
a change to how the table is computed (the steps' z below two successful runs, for one), a
committed study follows without its checkpoint, which a finished sweep deletes. The rows that
are not arms (a classical controller, a device run) come from the manifest, or, in manifests
written before it recorded them, from the directory's own ``table.csv``. The figures stay as
they are (the evaluation traces are not saved).

``--check`` writes nothing. Exit status: 0 when done (with ``--check``: every table is what this
code writes), 1 with ``--check`` when a table would change (named), 2 when a directory is not
a finished sweep (one line naming the file; the other directories are still done).
"""

from __future__ import annotations

import argparse
import json
import sys
import zipfile
from pathlib import Path

import numpy as np

from aero_jax.config import ConfigError
from aero_jax.learner import ppo
from aero_jax.store.checkpointer import old_format
from aero_jax.sweep import outputs, report, spec
from aero_jax.task.evaluation import THRESHOLD_DEG


def arm_stats_from_files(out) -> tuple[list[report.ArmStats], list[dict]]:
    """The per-arm statistics of a finished sweep in ``out`` and its non-arm rows, from files.

    The same statistics as :func:`aero_jax.sweep.report.arm_stats` of the run's result:
    ``metrics.npz`` keeps the arms in the sweep's order and the evaluation columns of
    ``deviation``/``voltage`` ``[arms, seeds, evaluations]`` and ``generalization`` ``[arms,
    seeds, profiles]``; labels and references come from ``manifest.json``. Raises
    :class:`ConfigError` naming the file at fault.
    """
    out = Path(out)
    manifest_path, metrics_path = out / "manifest.json", out / "metrics.npz"
    try:
        manifest = json.loads(manifest_path.read_text())
        arms_info = manifest["arms"]
    except FileNotFoundError:
        raise ConfigError(f"{manifest_path}: missing: not a finished sweep (its manifest is written last)") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"{manifest_path}: unreadable ({type(err).__name__}: {err})") from None
    try:
        with np.load(metrics_path) as z:
            arms = [str(a) for a in z["arms"]]
            seeds = len(z["seeds"])
            eval_steps, dev, volt, gen = (z[k] for k in ("eval_steps", "deviation", "voltage", "generalization"))
    except FileNotFoundError:
        raise ConfigError(f"{metrics_path}: missing") from None
    except (OSError, ValueError, KeyError, TypeError, IndexError, EOFError, zipfile.BadZipFile) as err:
        raise ConfigError(f"{metrics_path}: unreadable ({type(err).__name__}: {err})") from None
    if not isinstance(arms_info, dict) or sorted(arms_info) != sorted(arms):  # the manifest's keys are sorted
        raise ConfigError(f"{manifest_path}: its arms {list(arms_info)} are not metrics.npz's {arms}")
    shape = (len(arms), seeds, len(eval_steps))
    if dev.shape != shape or volt.shape != shape or gen.shape[:2] != shape[:2]:
        raise ConfigError(
            f"{metrics_path}: deviation {dev.shape}, voltage {volt.shape}, generalization "
            f"{gen.shape}: expected [arms, seeds, evaluations] = {list(shape)}"
        )
    # Every saved column is an evaluation, so the first one under 4 deg is the run's step.
    steps = ppo.steps_to_threshold(np.broadcast_to(eval_steps, dev.shape), dev, THRESHOLD_DEG)
    try:
        stats = [
            report.ArmStats(
                a,
                arms_info[a]["label"],
                arms_info[a]["reference"],
                seeds,
                steps[i],
                dev[i, :, -1],
                volt[i, :, -1],
                gen[i].mean(axis=-1),
            )
            for i, a in enumerate(arms)
        ]
    except (KeyError, TypeError) as err:
        raise ConfigError(
            f"{manifest_path}: an arm without its label or reference ({type(err).__name__}: {err})"
        ) from None
    return stats, _reference_rows(manifest_path, manifest)


def _reference_rows(manifest_path: Path, manifest: dict) -> list[dict]:
    """The table's rows that are not arms, as the manifest records them."""
    rows = manifest.get("reference_rows")
    if rows is None:
        raise ConfigError(old_format(manifest_path, "a manifest"))
    if not isinstance(rows, list) or not all(isinstance(r, dict) and "arm" in r for r in rows):
        raise ConfigError(
            f"{manifest_path}: 'reference_rows' must be a list of rows, each with an 'arm'; it was edited"
        )
    for i, row in enumerate(rows):  # the sweep file's rules: a hand-edited value is refused, not printed
        spec.check_reference_row(f"{manifest_path}: reference_rows[{i}]", row)
    return [dict(r) for r in rows]


def rerender(out, check: bool = False) -> list[str]:
    """Rewrite (unless ``check``) the tables of the finished sweep in ``out`` that differ from
    what this code writes, and its interval figure (``intervals.png``, which ``check`` does not
    compare: a figure's bytes depend on matplotlib's version); the names of the tables that
    differ(ed)."""
    stats, extra = arm_stats_from_files(out)
    changed = outputs.write_tables(Path(out), stats, extra, check=check)
    if not check:
        outputs.write_interval_figure(Path(out), stats)
    return changed


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m aero_jax.analysis.rerender", description=__doc__.split("\n\n")[0])
    p.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="a finished sweep's output directory")
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 when a table would change")
    args = p.parse_args(argv)
    return outputs.over_directories(
        args.dirs, rerender, args.check, (ConfigError, OSError), ("would change", "rewritten", "tables current")
    )


if __name__ == "__main__":
    sys.exit(main())
