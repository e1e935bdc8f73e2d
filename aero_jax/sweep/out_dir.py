"""What a sweep's output directory may hold, file by file: ``--force`` deletes nothing else.

A sweep writes its tables, figures and ``metrics.npz`` at the top, ``progress.csv`` and
``tb/ARM/seed_K/events.out.tfevents.*`` while it trains, ``checkpoint/`` (``latest.json`` and
``step_N/`` directories, each with a checksum manifest listing its files) and ``policies/``
(the same manifest). The study's readers write ``live/`` (:mod:`aero_jax.analysis.peek`) and
``robustness_map/`` (:mod:`aero_jax.analysis.robustness_map`, or another directory whose manifest
names that command) inside it. :func:`foreign` names
every path below the directory that none of them writes, checked against the checksum
manifests and the writers' own names (a ``checkpoint/model.pt``, ``tb/notes.md`` or
``live/notes.md`` is foreign); a directory that holds one is refused whatever the flags.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from aero_jax.store import files
from aero_jax.store.checkpointer import CHECKSUMS, POINTER

TOP_FILES = frozenset(
    {
        "metrics.npz",
        "table.csv",
        "table.md",
        "table.tex",
        "curves.png",
        "eval_trace.png",
        "intervals.png",
        "policies.json",
        "manifest.json",
        "progress.csv",
        ".lock",
    }
)
"""The plain files a sweep writes at the top of its output directory."""
LIVE_FILES = frozenset({"table.md", "curves.png"})  # aero_jax.analysis.peek's
MAP_FILES = frozenset({"robustness_map.npz", "manifest.json", "table.md", "table.csv", "map.png"})
"""The robustness map's own files; it writes ``ARM.png`` beside them."""
_STEP = re.compile(r"^step_\d+$")
_SEED = re.compile(r"^seed_\d+$")
_EVENTS = re.compile(r"^events\.out\.tfevents\.")
_TEMP = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")  # aero_jax.store.files' temporary files


def _tree(directory: Path) -> list[str]:
    """Relative POSIX paths of every file, link and empty directory under ``directory``
    (links are not followed)."""
    out = []
    for p in sorted(directory.rglob("*")):
        if p.is_symlink() or p.is_file() or (p.is_dir() and not any(p.iterdir())):
            out.append(p.relative_to(directory).as_posix())
    return out


def _listed(directory: Path) -> set[str] | None:
    """The files ``directory/checksums.json`` lists (and itself), None without a readable one."""
    try:
        listed = json.loads((directory / CHECKSUMS).read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return {*listed, CHECKSUMS} if isinstance(listed, dict) else None


def _checksummed(directory: Path, prefix: str) -> list[str]:
    """The paths of a directory with a checksum manifest that the manifest does not list; one
    still being written (no manifest yet: orbax's own layout) is taken as orbax's."""
    listed = _listed(directory)
    if listed is None:
        return []
    return [f"{prefix}/{rel}" for rel in _tree(directory) if rel not in listed and not _TEMP.match(Path(rel).name)]


def _checkpoint(directory: Path) -> list[str]:
    bad = []
    for p in sorted(directory.iterdir()):
        name = f"checkpoint/{p.name}"
        if p.is_symlink():
            bad.append(name)
        elif p.is_dir() and (_STEP.match(p.name) or files.ORBAX_TEMP in p.name):
            bad += _checksummed(p, name)
        elif not (p.is_file() and (p.name == POINTER or _TEMP.match(p.name))):
            bad.append(name + ("/" if p.is_dir() else ""))
    return bad


def _tb(directory: Path) -> list[str]:
    """``tb/RUN/seed_K/events.out.tfevents.*`` only (:mod:`aero_jax.store.scalar_log`)."""
    bad = []
    for rel in _tree(directory):
        parts = rel.split("/")
        link = (directory / rel).is_symlink()
        if link or len(parts) != 3 or not _SEED.match(parts[1]) or not _EVENTS.match(parts[2]):
            bad.append(f"tb/{rel}")
    return bad


def _flat(directory: Path, prefix: str, names: frozenset, pngs: bool = False) -> list[str]:
    """A reader's directory: only its own file names (and, with ``pngs``, any ``*.png``)."""
    bad = []
    for rel in _tree(directory):
        ok = (
            "/" not in rel
            and not (directory / rel).is_symlink()
            and (directory / rel).is_file()
            and (rel in names or _TEMP.match(rel) or (pngs and rel.endswith(".png")))
        )
        if not ok:
            bad.append(f"{prefix}/{rel}")
    return bad


def _is_map(directory: Path) -> bool:
    """Whether ``directory`` holds a robustness map (its manifest names the command)."""
    try:
        command = json.loads((directory / "manifest.json").read_text()).get("command", "")
    except (OSError, ValueError, AttributeError):
        return False
    return isinstance(command, str) and command.startswith(
        ("python -m aero_jax.analysis.robustness_map", "python -m aero_jax.sweep.robustness_map")
    )


def foreign(out: Path) -> list[str]:
    """Every path under ``out`` (relative, ``/`` after a directory) that no sweep and none of its
    readers writes; ``[]`` when ``out`` holds only theirs (or does not exist)."""
    out = Path(out)
    if not out.is_dir():
        return []
    bad = []
    for p in sorted(out.iterdir()):
        name, is_dir = p.name, p.is_dir() and not p.is_symlink()
        if not is_dir:
            if p.is_symlink() or not (name in TOP_FILES or _TEMP.match(name)):
                bad.append(name)
        elif name == "checkpoint":
            bad += _checkpoint(p)
        elif name == "policies":
            bad += _checksummed(p, name)
        elif name == "policies.tmp":
            pass  # the staging directory of policy_files.save_policies, orbax's layout
        elif name == "tb":
            bad += _tb(p)
        elif name == "live":
            bad += _flat(p, name, LIVE_FILES)
        elif name == "robustness_map" or _is_map(p):  # the default --out, or another name given to it
            bad += _flat(p, name, MAP_FILES, pngs=True)
        else:
            bad.append(name + "/")
    return bad


def describe_foreign(out: Path, bad: list[str]) -> str:
    """The one-line refusal of a directory holding ``bad``."""
    return (
        f"--out {out}: holds files a sweep did not write ({', '.join(bad[:5])}{', ...' if len(bad) > 5 else ''});"
        f" nothing was changed: move them, or give --out a new or empty directory"
    )
