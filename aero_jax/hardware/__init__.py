"""The hardware adapter: evaluate and train policies on a Quanser Aero 2 (or its twin).

    python -m aero_jax.hardware eval   --backend sim|quanser --policy PATH  # the 80 s profile
    python -m aero_jax.hardware train  --backend sim|quanser --steps N --out DIR
    python -m aero_jax.hardware check  --backend sim|quanser              # the pitch encoder's sign
    python -m aero_jax.hardware excite --backend sim|quanser --out DIR    # data for aero_jax.identify

Modules, bottom up:

* :mod:`~aero_jax.hardware.backend`: the six-call device protocol, the fault types, and
  :class:`~aero_jax.hardware.backend.TimedBackend` (every call under a deadline);
* :mod:`~aero_jax.hardware.quanser`: the real Aero 2 through Quanser's HIL API (lazy import);
* :mod:`~aero_jax.hardware.sim`: the numpy hardware twin (noise, quantisation, latency,
  mismatch, faults; ``--fault NAME[@READ]`` on the command line);
* :mod:`~aero_jax.hardware.realtime`: clocks and the 0.1 s deadline loop with overrun counting;
* :mod:`~aero_jax.hardware.safety`: limits, stuck-sensor and plausibility checks, the safe-stop
  sequence that always completes, the deferred-interrupt section;
* :mod:`~aero_jax.hardware.model_check`: a reading that stays put where the plant model says the
  beam cannot rest under the applied drive (a sensor frozen under a constant drive, a wrong zero);
* :mod:`~aero_jax.hardware.locks`: one process per output directory and per board;
* :mod:`~aero_jax.hardware.logs`: the crash-proof transition and event logs (the one
  ``EVENT key=value`` line format of every command);
* :mod:`~aero_jax.hardware.policy_np`: the policy's forward pass in numpy;
* :mod:`~aero_jax.hardware.host_env`: the device in its real-time loop, and the problem
  formulation on the host (the ``aero_jax.task.formulation`` functions with ``xp=numpy``);
* :mod:`~aero_jax.hardware.device_eval`: the 80 s profile on the device;
* :mod:`~aero_jax.hardware.train`: PPO with host rollouts and the jitted SB3 update, a progress
  line with the ETA per update, and the sweep's live logs (``progress.csv``, ``tb/``:
  :mod:`aero_jax.store.scalar_log`);
* :mod:`~aero_jax.hardware.excite`: the excitation experiment for the identification;
* :mod:`~aero_jax.hardware.plots`: the evaluation trace and the learning curve;
* :mod:`~aero_jax.hardware.options`: the options every subcommand shares, their checks
  (:class:`~aero_jax.hardware.options.UsageError`) and the device they build;
* :mod:`~aero_jax.hardware.cli`: the subcommands (``excite``'s is in its module);
* :mod:`~aero_jax.hardware.interrupts`: Ctrl-C recorded as well as raised (a ``KeyboardInterrupt``
  lost in a garbage-collection callback is raised again where it matters).

Nothing here imports ``quanser`` until the quanser backend opens, and importing the package
imports nothing else (the names below load on first use): ``python -m aero_jax.hardware`` takes
over Ctrl-C before JAX is imported.
"""

import importlib

_EXPORTS = {
    "Backend": "backend",
    "HardwareFault": "backend",
    "Reading": "backend",
    "FakeClock": "realtime",
    "RealClock": "realtime",
    "Ticker": "realtime",
    "SafetyConfig": "safety",
    "Faults": "sim",
    "SimBackend": "sim",
    "SimConfig": "sim",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"aero_jax.hardware.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'aero_jax.hardware' has no attribute {name!r}")
