"""``python -m aero_jax.hardware``: see :mod:`aero_jax.hardware.cli`.

The SIGINT handler goes in before anything imports JAX (:mod:`aero_jax.hardware.interrupts`):
a Ctrl-C during the imports or the start-up compiles ends the command with 130, the device
unopened; once the command is over, further Ctrl-Cs are ignored, so Python's exit handlers
and its finalization run undisturbed (exit 130, not -2 or an ``atexit`` traceback).
"""

import sys

from aero_jax.hardware.interrupts import INTERRUPTS

INTERRUPTS.install(early=True)
try:
    from aero_jax.hardware.cli import main

    code = main()
except KeyboardInterrupt:  # before main's own handling began (the imports, the arguments)
    print("interrupted before the device was opened: nothing was driven", file=sys.stderr)
    code = 130
INTERRUPTS.quiet()
raise SystemExit(code)
