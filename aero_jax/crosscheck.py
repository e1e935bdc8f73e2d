"""``python -m aero_jax.crosscheck``: the command of :mod:`aero_jax.tools.crosscheck`."""

from aero_jax.tools.crosscheck import main

if __name__ == "__main__":
    main()
