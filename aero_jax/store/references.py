"""Where a path to a committed reference (``results/reference/...``) is found from any directory.

The examples and the docs name the committed studies by their path in the checkout
(``results/reference/ablations``): :func:`resolve_reference` finds them from whatever directory
the command runs in, for the hardware eval's ``--policy`` and the formulation search's
``pareto_reference`` alike. The wheel carries no ``results/`` (only the configs, sweeps and
search examples, :mod:`aero_jax.config`): from an installed wheel a reference is found under the
current directory or not at all.
"""

from __future__ import annotations

import logging
from pathlib import Path

log = logging.getLogger("aero_jax")

CHECKOUT = Path(__file__).resolve().parents[2]
"""The checkout this package runs from (where ``results/reference/`` is committed)."""


def resolve_reference(path: str | Path, what: str = "--policy") -> Path:
    """``path``, or, when it is relative, missing under the current directory and present in the
    package's checkout, the checkout's (``--policy results/reference/ablations`` worked only
    from the repository root). ``what`` names the option or field in the log line."""
    p = Path(path)
    if p.is_absolute() or p.exists() or not (CHECKOUT / p).exists():
        return p
    log.info("%s %s: not under %s; using the aero_jax checkout's %s", what, path, Path.cwd(), CHECKOUT / p)
    return CHECKOUT / p
