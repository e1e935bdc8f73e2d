"""The hardware adapter: evaluate and train policies on a Quanser Aero 2 (or its twin).

Modules, bottom up:

* :mod:`~aero_jax.hardware.backend`: the six-call device protocol, the fault types, and
  :class:`~aero_jax.hardware.backend.TimedBackend` (every call under a deadline);
* :mod:`~aero_jax.hardware.quanser`: the real Aero 2 through Quanser's HIL API (lazy import);
* :mod:`~aero_jax.hardware.sim`: the numpy hardware twin (noise, quantisation, latency,
  mismatch, faults; ``--fault NAME[@READ]`` on the command line);
* :mod:`~aero_jax.hardware.realtime`: clocks and the 0.1 s deadline loop with overrun counting;
* :mod:`~aero_jax.hardware.safety`: limits, stuck-sensor and plausibility checks, the safe-stop
  sequence that always completes, the deferred-interrupt section;
* :mod:`~aero_jax.hardware.logs`: the crash-proof transition and event logs;
* :mod:`~aero_jax.hardware.policy_np`: the policy's forward pass in numpy;
* :mod:`~aero_jax.hardware.host_env`: the device in its real-time loop, and the problem
  formulation on the host (the ``aero_jax.task.formulation`` functions with ``xp=numpy``);
* :mod:`~aero_jax.hardware.device_eval`: the 80 s profile on the device;
* :mod:`~aero_jax.hardware.train`: PPO with host rollouts and the jitted SB3 update;
* :mod:`~aero_jax.hardware.plots`, :mod:`~aero_jax.hardware.cli`.

Nothing here imports ``quanser`` until the quanser backend opens.
"""

from aero_jax.hardware.backend import Backend, HardwareFault, Reading
from aero_jax.hardware.realtime import FakeClock, RealClock, Ticker
from aero_jax.hardware.safety import SafetyConfig
from aero_jax.hardware.sim import Faults, SimBackend, SimConfig

__all__ = ["Backend", "FakeClock", "Faults", "HardwareFault", "RealClock", "Reading",
           "SafetyConfig", "SimBackend", "SimConfig", "Ticker"]
