"""Old module paths of the study's readers, kept for one release (0.2; removed in 0.3).

The readers moved from ``aero_jax.sweep`` to :mod:`aero_jax.analysis`. Each old path is a
two-line module that calls :func:`forward`: importing it returns the new module (with a
``DeprecationWarning``), and ``python -m`` on it runs the new module's command."""

from __future__ import annotations

import importlib
import runpy
import sys
import warnings


def forward(name: str, target: str) -> None:
    """Make the module ``name`` (an old path) stand for ``target``; run ``target`` as a script
    when ``name`` is ``"__main__"`` (``python -m OLD.PATH``)."""
    if name == "__main__":
        runpy.run_module(target, run_name="__main__", alter_sys=True)
        return
    warnings.warn(f"{name} moved to {target}; the old path goes in aero_jax 0.3", DeprecationWarning, stacklevel=3)
    sys.modules[name] = importlib.import_module(target)
