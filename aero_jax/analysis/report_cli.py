"""The end of a reader's command line: its markdown printed and, with ``--out``, written."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

from aero_jax.config import ConfigError
from aero_jax.store.files import atomic_write_text


def run(build: Callable[[], str], out: Path | None) -> int:
    """``build()``'s markdown on stdout and (``out``) written atomically: exit status 0; a
    ConfigError from ``build`` or the write is one line on stderr and 2, with nothing written."""
    try:
        text = build()
        if out:
            try:
                atomic_write_text(out, text)
            except OSError as err:
                raise ConfigError(f"--out {out}: {err.strerror or err}") from None
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(text, end="")
    return 0
