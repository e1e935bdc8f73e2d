"""Session-wide test setup: one persistent XLA compilation cache for this test session.

Many tests compile the same small programs again: every launch of ``python -m aero_jax.sweep``
in a subprocess (a stop and its resume, each of several processes) and in-process runs of the
same tiny sweep shapes. JAX's persistent cache (``JAX_COMPILATION_CACHE_DIR``, inherited by the
subprocesses) stores each executable that took over a second to compile, keyed by the program,
its devices and XLA's flags, so a second launch loads it instead (here: a tiny sweep 36 s ->
14 s, metrics bit-identical). The directory is new for each session and removed after it, so
nothing carries over between runs; a cache given by the environment is left alone.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _CACHE = tempfile.mkdtemp(prefix="aero_jax_test_xla_cache_")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
