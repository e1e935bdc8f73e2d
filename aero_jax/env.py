"""The functional Aero 2 pitch environment, the package's public entry point::

    from aero_jax import env
    params = env.make_params("new_setting", normalize_action=False)
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

The definitions live in :mod:`aero_jax.task.env` (with the plant in :mod:`aero_jax.task.plant`
and the formulation in :mod:`aero_jax.task.formulation`); this module re-exports them.
"""

from aero_jax.task.env import *  # noqa: F401,F403
from aero_jax.task.env import __all__  # noqa: F401
