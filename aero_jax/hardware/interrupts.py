"""Ctrl-C as a recorded fact, acted on at safe points: the device commands' SIGINT handler.

Python's own handler raises ``KeyboardInterrupt`` wherever the main thread happens to be. Where
that is a garbage-collection callback or a finalizer (JAX's ``_xla_gc_callback`` runs during the
start-up compiles) the exception is printed as "Exception ignored in ..." and lost: the command
then opened the device and drove it to the end, exit 0 (issue 27). Where it is a JAX compile,
the interpreter can exit with XLA's compile threads still running: a segfault (exit -11, seen
on the twin). So the handler here only *records* the interrupt (:attr:`Interrupts.count`), and
:meth:`Interrupts.check` raises ``KeyboardInterrupt`` at the points where it is safe and where
it matters: before the device opens and at every control period
(:class:`~aero_jax.hardware.host_env.Device`: within one period, 0.1 s, while the device
runs), and when the command ends (:mod:`aero_jax.hardware.cli`). A Ctrl-C during JAX work (the
start-up compiles, the PPO update, an evaluation's scoring) takes effect when that work returns;
the update was already a held section (:class:`~aero_jax.hardware.safety.DeferInterrupt`).
Further Ctrl-Cs are only counted: the first has already started the safe stop, and a second
``KeyboardInterrupt`` in the middle of it, in the CLI's handler or in Python's exit tore the
exit apart (exit -2, an ``atexit`` traceback).

``python -m aero_jax.hardware`` installs the handler before it imports anything else (JAX
included), and ignores SIGINT once the command is over (:meth:`Interrupts.quiet`). This module
imports nothing of JAX.
"""

from __future__ import annotations

import signal
import threading


class Interrupts:
    """The process's record of Ctrl-C (one instance, :data:`INTERRUPTS`)."""

    def __init__(self):
        self.count = 0
        """Ctrl-Cs received since :meth:`install` (or :meth:`reset`)."""
        self.early = False
        """Installed by the entry point before the imports: ``main`` keeps its record."""
        self._previous = None
        self._installed = False

    @property
    def pending(self) -> bool:
        return self.count > 0

    def handler(self, signum, frame) -> None:
        self.count += 1

    def install(self, early: bool = False) -> None:
        """Make :meth:`handler` the SIGINT handler (main thread only). A second install keeps
        the record of one made ``early`` (by the entry point) and resets any other."""
        if threading.current_thread() is not threading.main_thread():
            return
        if not (self._installed and self.early):
            self.count = 0
        if not self._installed:
            self._previous = signal.getsignal(signal.SIGINT)
        self.early = self.early or early
        self._installed = True
        signal.signal(signal.SIGINT, self.handler)

    def uninstall(self) -> None:
        """The handler that was there before :meth:`install` (in-process callers, tests); the
        entry point's early install stays."""
        if not self._installed or self.early or threading.current_thread() is not threading.main_thread():
            return
        signal.signal(signal.SIGINT, self._previous if self._previous is not None else signal.default_int_handler)
        self._installed = False

    def quiet(self) -> None:
        """From now on Ctrl-C is ignored: the command is over and Python's exit handlers run.
        ``SIG_IGN``, not a Python handler: Python's finalization puts a Python handler back to the
        default disposition, and a Ctrl-C after that killed the process (exit -2)."""
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)

    def check(self) -> None:
        """Raise ``KeyboardInterrupt`` if a Ctrl-C arrived since the install."""
        if self.count:
            raise KeyboardInterrupt

    def reset(self) -> None:
        self.count = 0


INTERRUPTS = Interrupts()
