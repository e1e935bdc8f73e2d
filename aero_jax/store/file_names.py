"""The one rule that turns a name the user chose (an arm's) into a file or directory name.

Used everywhere an arm becomes a path: ``tb/ARM/seed_K`` (:mod:`aero_jax.store.scalar_log`),
the robustness map's ``ARM.png`` (:mod:`aero_jax.analysis.robustness_render`), the twin-units
table's files. The rule is injective, so two arms never share a file:

* ``%``, ``/``, ``\\`` and every control or other non-printing character are written as ``%XX``
  (their UTF-8 bytes in hex), as in a URL;
* a leading ``.`` is written ``%2E`` (no hidden file, no ``.`` or ``..``, nothing that looks
  like :mod:`aero_jax.store.files`' temporary files);
* everything else is kept: the project's arm names (``baseline+norm|dead_zone=1V``) are their
  own file names.

:func:`check_names` refuses (before anything compiles) the names that no file name can carry
or that a table cannot show: a control character (a newline breaks ``table.md``), a file name
longer than :data:`MAX_BYTES`, and two names whose file names differ only in case (one
directory on a case-insensitive file system).
"""

from __future__ import annotations

import unicodedata

MAX_BYTES = 200
"""The longest file name an arm may get, in UTF-8 bytes: file systems allow 255, and the
robustness map adds ``.png``, :mod:`aero_jax.store.files` ``.NAME.xxxxxxxx.tmp`` around it."""
_ESCAPED = frozenset("%/\\")


def _escape(c: str) -> str:
    return "".join(f"%{b:02X}" for b in c.encode("utf-8"))


def _unprintable(c: str) -> bool:
    return unicodedata.category(c)[0] in "CZ" and c != " "  # control, format, line/paragraph separators


def file_name(name: str) -> str:
    """``name`` as one path component (no separator, not hidden, not ``.``/``..``); distinct
    names give distinct file names. ``"x/y" -> "x%2Fy"``, ``".." -> "%2E."``."""
    out = "".join(_escape(c) if c in _ESCAPED or _unprintable(c) else c for c in name)
    return "%2E" + out[1:] if out.startswith(".") else out


def check_names(names, what: str = "arm") -> None:
    """Refuse (``ValueError``, one line) the names no file or table can carry: empty, with a
    control character, a file name over :data:`MAX_BYTES` bytes, or two that differ only in the
    case of their file names."""
    seen: dict[str, str] = {}
    for name in names:
        if not name:
            raise ValueError(f"{what} '': a name must not be empty")
        bad = [c for c in name if _unprintable(c)]
        if bad:
            raise ValueError(
                f"{what} {name!r}: holds the control character(s) {''.join(bad)!r}, which break the "
                f"tables and file names; rename it"
            )
        size = len(file_name(name).encode("utf-8"))
        if size > MAX_BYTES:
            raise ValueError(
                f"{what} {name[:40]!r}...: its file name would be {size} bytes, more than {MAX_BYTES} "
                f"(file systems allow 255); give it a shorter name"
            )
        key = file_name(name).casefold()
        if key in seen:
            raise ValueError(
                f"{what}s {seen[key]!r} and {name!r}: their file names differ only in case, one "
                f"directory on a case-insensitive file system; rename one"
            )
        seen[key] = name
