"""The task: the Aero 2 plant, the paper's problem formulations, the functional environment
and the 80 s evaluation. Pure JAX; imports nothing above it (no orbax, no matplotlib)."""
