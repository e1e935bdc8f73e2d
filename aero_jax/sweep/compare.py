"""Moved to :mod:`aero_jax.analysis.compare` (this path is kept for the 0.2 release only)."""

from aero_jax.sweep._moved import forward

forward(__name__, "aero_jax.analysis.compare")  # noqa: E702
