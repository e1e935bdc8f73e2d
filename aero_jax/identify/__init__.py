"""System identification of the Aero 2 pitch axis from transition logs.

    python -m aero_jax.hardware excite --backend sim|quanser --out DIR     # the data
    python -m aero_jax.identify DIR [DIR ...] --out FILE.toml [--fit NAME,...] [--plot]

Modules: :mod:`~aero_jax.identify.logs` (reading and checking logs, windows),
:mod:`~aero_jax.identify.model` (the differentiable simulation through ``plant.step``),
:mod:`~aero_jax.identify.fit` (optax + Levenberg-Marquardt, curvature, identifiability),
:mod:`~aero_jax.identify.run` (:func:`identify`), :mod:`~aero_jax.identify.report` (the plant
file and the plot), :mod:`~aero_jax.identify.validate` (the twin study in
``results/reference/identification``).
"""

from aero_jax.identify.fit import DEFAULT_FIT, FitOptions
from aero_jax.identify.logs import LogError
from aero_jax.identify.run import identify

__all__ = ["DEFAULT_FIT", "FitOptions", "LogError", "identify"]
