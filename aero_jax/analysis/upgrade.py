"""``python -m aero_jax.analysis.upgrade DIR [DIR ...] [--check]``: outputs of an older aero_jax
in today's format.

    python -m aero_jax.analysis.upgrade results/reference/ablations results/reference/hardware_twin
    python -m aero_jax.analysis.upgrade --check results/reference/*/

What it rewrites, leaving every number and every orbax file as it is:

* a sweep's ``policies.json`` without hashes and ``policies/`` without a checksum manifest get
  both (:func:`aero_jax.learner.policy_files.upgrade_policies`);
* a sweep's ``manifest.json`` without ``reference_rows`` gets the rows of its ``table.csv`` that
  are not arms (what the run wrote), and without ``layout`` / ``chunk_wall_s`` gets the device
  count its ``device`` line names and ``null`` for what the run did not record; the fields it added
  are listed under ``upgraded``;
* a checkpoint directory (a sweep's ``checkpoint/``, a hardware run's ``checkpoints/``) without
  checksums gets its manifest and a self-hashed ``latest.json``
  (:meth:`aero_jax.store.checkpointer.Checkpointer.upgrade`).

Today's code refuses those older files with one line that names this command. ``--check``
writes nothing. Exit status: 0 when done (with ``--check``: nothing to upgrade), 1 with
``--check`` when something would change (named), 2 when a directory holds nothing of aero_jax or
is damaged (one line naming the file; the other directories are still done).
"""

from __future__ import annotations

import csv
import re
import sys
from pathlib import Path

from aero_jax.config import ConfigError
from aero_jax.learner import policy_files
from aero_jax.store import files
from aero_jax.store.checkpointer import POINTER, Checkpointer, CheckpointError
from aero_jax.sweep.outputs import over_directories

MANIFEST = "manifest.json"
CHECKPOINT_DIRS = ("checkpoint", "checkpoints")
"""A sweep's resumable state and a hardware run's checkpoints."""


def _non_arm_rows(table: Path, arms) -> list[dict]:
    """The rows of a ``table.csv`` that are not arms (a classical controller, a device run)."""
    if not table.is_file():
        return []
    rows = []
    try:
        with open(table, newline="") as fh:
            for row in csv.DictReader(fh):
                if row.get("arm") not in arms:
                    rows.append(
                        {
                            k: (_number(v) if k not in ("arm", "reference") else v)
                            for k, v in row.items()
                            if v not in ("", None)
                        }
                    )
    except (OSError, ValueError, csv.Error) as err:
        raise ConfigError(f"{table}: its rows that are not arms are unreadable ({type(err).__name__}: {err})") from None
    return rows


def _number(text: str):
    value = float(text)
    return int(value) if value.is_integer() and "." not in text and "e" not in text.lower() else value


def _of_aero_jax(manifest) -> bool:
    """Whether a ``manifest.json`` is one aero_jax wrote: every command's names its ``arms`` (a
    sweep's, the SB3 cross-check's, a robustness map's) or carries
    :func:`aero_jax.store.provenance.record` (``packages``, ``platform``). ``{"x": 1}`` was
    called "current"."""
    return isinstance(manifest, dict) and ("arms" in manifest or {"packages", "platform"} <= manifest.keys())


def _manifest_upgrade(out: Path) -> dict | None:
    """The upgraded ``manifest.json`` of ``out``, or None when it is current (or absent)."""
    path = out / MANIFEST
    if not path.is_file():
        return None
    manifest = files.read_json(path, "the sweep's manifest", error=ConfigError)
    if not _of_aero_jax(manifest):
        raise ConfigError(
            f"{path}: not a manifest of aero_jax (no sweep, arms or provenance record); nothing to upgrade"
        )
    if "sweep" not in manifest or "arms" not in manifest:
        return None  # another command's manifest (the SB3 cross-check's, a map's): not a sweep's
    added = {}
    if "reference_rows" not in manifest:
        added["reference_rows"] = _non_arm_rows(out / "table.csv", manifest.get("arms", {}))
    if "layout" not in manifest:
        m = re.match(r"(\d+) x ", str(manifest.get("device", "")))
        added["layout"] = {"devices": int(m.group(1)) if m else None, "runs_at_once": None}
    if "chunk_wall_s" not in manifest:
        added["chunk_wall_s"] = None
    if not added:
        return None
    return {
        **manifest,
        **added,
        "upgraded": {
            "by": "python -m aero_jax.analysis.upgrade",
            "added": sorted(added),
            "note": "null: not recorded by the run",
        },
    }


def upgrade(out, check: bool = False) -> list[str]:
    """Upgrade (unless ``check``) what ``out`` holds in an older format; what was (would be) changed."""
    out = Path(out)
    if not out.is_dir():
        raise ConfigError(f"{out}: {'not a directory' if out.exists() else 'no such directory'}")
    known = [out / MANIFEST, out / policy_files.POLICIES_INDEX, *(out / d / POINTER for d in CHECKPOINT_DIRS)]
    if not any(p.is_file() for p in known):
        raise ConfigError(f"{out}: holds no sweep output, policies or checkpoint of aero_jax")
    changed = []
    if (out / policy_files.POLICIES_INDEX).is_file():
        index = files.read_json(out / policy_files.POLICIES_INDEX, "the policy index", error=CheckpointError)
        if "index_sha256" not in index and "checksums_sha256" not in index:
            changed.append(policy_files.POLICIES_INDEX)
            if not check:
                policy_files.upgrade_policies(out)
    for d in CHECKPOINT_DIRS:
        pointer = out / d / POINTER
        if pointer.is_file():
            record = files.read_json(pointer, "the checkpoint pointer", error=CheckpointError)
            if "pointer_sha256" not in record and "checksums_sha256" not in record:
                changed.append(f"{d}/")
                if not check:
                    Checkpointer(out / d).upgrade()
    manifest = _manifest_upgrade(out)
    if manifest is not None:
        changed.append(MANIFEST)
        if not check:
            files.atomic_write_json(out / MANIFEST, manifest)
    return changed


def main(argv=None) -> int:
    from aero_jax.sweep.cli import OneLineParser

    p = OneLineParser(prog="python -m aero_jax.analysis.upgrade", description=__doc__.split("\n\n")[0])
    p.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="a sweep output or hardware run directory")
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 when something would change")
    args = p.parse_args(argv)
    return over_directories(
        args.dirs,
        upgrade,
        args.check,
        (ConfigError, CheckpointError, OSError),
        ("would be upgraded", "upgraded", "current"),
    )


if __name__ == "__main__":
    sys.exit(main())
