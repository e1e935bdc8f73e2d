"""``python -m aero_jax.sweep``: see :mod:`aero_jax.sweep.cli`.

Once the command is over (or its first Ctrl-C has been reported), further Ctrl-Cs are ignored:
a second one during Python's exit handlers (orbax's, JAX's) printed "Exception ignored in
atexit callback ... KeyboardInterrupt" after the command's one line (#37 item 7).
"""

import signal
import sys

from aero_jax.sweep import cli

cli.QUIET_AFTER_INTERRUPT = True
code = cli.main()
signal.signal(signal.SIGINT, signal.SIG_IGN)
sys.exit(code)
