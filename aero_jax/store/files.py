"""Atomic writes and checked reads.

Every write goes to a temporary file in the destination's directory, is fsync-ed, gets the mode
the user's umask asks for (normally ``0644``), replaces the destination with ``os.replace`` and
fsyncs the directory: a reader sees the old file or the new one, never half of either.
:func:`remove_stale_temps` deletes what a killed write left behind. :func:`read_json` turns every
way a JSON file can be unreadable into one :class:`FileFormatError` naming the file.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

# tempfile.mkstemp names: prefix + 8 characters of "abcdefghijklmnopqrstuvwxyz0123456789_"
_TEMP_RE = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")
ORBAX_TEMP = ".orbax-checkpoint-tmp"
"""What orbax puts in the name of a step directory it has not committed yet."""


class FileFormatError(ValueError):
    """A file that should hold data of ours is missing, unreadable, empty or malformed.

    The message is one line naming the file and the problem.
    """


def current_umask() -> int:
    """The process umask, read without changing it where possible.

    Linux reports it in ``/proc/self/status`` (no race with other threads). Elsewhere it is
    read with ``os.umask(0); os.umask(old)``, which for an instant leaves umask 0 for any other
    thread creating a file; acceptable here (results are written from one thread).
    """
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0)
    os.umask(old)
    return old


def fsync_dir(directory: Path) -> None:
    """Make a rename/creation in ``directory`` durable (no-op where directories can't be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a same-directory temp file and ``os.replace``.

    ``mkstemp`` creates the temp file ``0600``; it is chmod-ed to ``0o666 & ~umask`` before the
    rename so the result has the mode an ordinary ``open(path, "w")`` would give.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fchmod(fh.fileno(), 0o666 & ~current_umask())
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path, obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON to ``path`` atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def atomic_savez(path, **arrays) -> None:
    """``np.savez`` to ``path`` atomically."""
    import numpy as np

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def atomic_save_figure(fig, path, dpi: int = 120) -> None:
    """Save a matplotlib figure to ``path`` atomically (the format from the suffix) and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", dpi=dpi)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display on a device host or in CI), imported
    here, when a figure is drawn: importing the package never loads matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def remove_stale_temps(directory, temp_dirs: tuple[str, ...] = ()) -> list[Path]:
    """Delete what killed writes left under ``directory`` (recursively); the removed paths.

    Removes the ``.NAME.XXXXXXXX.tmp`` files of :func:`atomic_write_bytes`, orbax's
    ``*.orbax-checkpoint-tmp-*`` directories and the directories named in ``temp_dirs`` (a
    writer's own staging directories). Call it only while holding the directory's lock: a
    concurrent writer's temp files look exactly like stale ones.
    """
    directory = Path(directory)
    removed: list[Path] = []
    if not directory.is_dir():
        return removed
    for root, dirs, files in os.walk(directory):
        root_p = Path(root)
        for name in files:
            if _TEMP_RE.match(name):
                (root_p / name).unlink(missing_ok=True)
                removed.append(root_p / name)
        for name in list(dirs):
            if name in temp_dirs or ORBAX_TEMP in name:
                shutil.rmtree(root_p / name, ignore_errors=True)
                removed.append(root_p / name)
                dirs.remove(name)  # don't walk into what was just deleted
    return sorted(removed)


def _parse_json_bytes(path, data: bytes, what: str, error=FileFormatError):
    """``data`` (the contents of ``path``) parsed as JSON; ``error`` naming the file otherwise."""
    if not data.strip():
        raise error(f"{path}: empty ({what}); it was truncated or never written")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise error(f"{path}: not UTF-8 text (byte {err.start}); the file is corrupted") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise error(
            f"{path}: not valid JSON ({err.msg} at line {err.lineno} column "
            f"{err.colno}); the file is corrupted or was edited"
        ) from None


def read_json_bytes(path, what: str, error=FileFormatError):
    """``(parsed JSON, raw bytes)`` of ``path``; a missing, unreadable, empty, non-UTF-8 or
    non-JSON file raises ``error`` (default :class:`FileFormatError`) naming the file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise error(f"{path}: missing ({what})") from None
    except OSError as err:
        raise error(f"{path}: cannot be read ({err.strerror})") from None
    return _parse_json_bytes(path, data, what, error), data


def read_json(path, what: str, kind: type = dict, error=FileFormatError):
    """The JSON of ``path``, checked to be a ``kind`` (default an object); ``error`` otherwise."""
    obj, _ = read_json_bytes(path, what, error)
    if not isinstance(obj, kind):
        raise error(
            f"{path}: holds a JSON {type(obj).__name__}, not {'an object' if kind is dict else kind.__name__} ({what})"
        )
    return obj
