import sys

from aero_jax.export.cli import main

sys.exit(main())
