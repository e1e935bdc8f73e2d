"""``python -m aero_jax.classical``: the command of :mod:`aero_jax.tools.classical`."""

from aero_jax.tools.classical import main

if __name__ == "__main__":
    main()
