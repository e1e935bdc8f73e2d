"""``python -m aero_jax.bench``: the command of :mod:`aero_jax.tools.bench`."""

import sys

from aero_jax.tools.bench import main

if __name__ == "__main__":
    sys.exit(main())
