import sys

from aero_jax.sweep.cli import main

sys.exit(main())
