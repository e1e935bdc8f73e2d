import sys

from aero_jax.tune.cli import main

sys.exit(main())
