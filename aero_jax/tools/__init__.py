"""Tools around the study: the benchmark, the SB3 cross-check and the classical controller.
Each is a ``python -m aero_jax.NAME`` command; none is imported by the study itself."""
