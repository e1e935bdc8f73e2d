"""The paper's 80 s evaluation profile run on the device, scored by ``aero_jax.task.evaluation``.

The run is the one of :func:`aero_jax.task.evaluation.rollout` (the Baseline's fixed profile from
0 deg, 800 steps, the arm's own scaling, the policy's mean as the action, no penalty) with the
device as the plant: the beam first settles at 0 V to rest near 0 deg (the JAX run starts at
rest at exactly 0), then 800 real-time periods follow. The metrics are computed by
:func:`aero_jax.task.evaluation.metrics` and :func:`aero_jax.task.evaluation.segment_metrics` on the
recorded trace, so the device's numbers and the simulation's are the same definitions. A
safety stop (or the formulation's pitch limit) counts as the simulation's crash: from that
step on every step is scored with the worst deviation and the full voltage.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from aero_jax.hardware.backend import RecoveryLimitExceeded
from aero_jax.hardware.host_env import Device, HostEnv
from aero_jax.hardware.policy_np import NumpyPolicy
from aero_jax.store.files import atomic_savez
from aero_jax.task import evaluation
from aero_jax.task import formulation as fm


@dataclasses.dataclass
class DeviceEval:
    """One evaluation on the device: arrays ``[800]`` and the paper's metrics."""

    theta: np.ndarray
    """Pitch after step t [rad]."""
    target: np.ndarray
    """Target shown at step t [rad]."""
    voltage: np.ndarray
    """Voltage applied at step t [V]."""
    crashed: np.ndarray
    """The pitch limit or the safety limit had been reached by step t."""
    deviation_deg: float
    voltage_mean: float
    crashed_any: bool
    settled: bool
    segments: dict

    def metrics(self) -> dict:
        return {
            "deviation_deg": self.deviation_deg,
            "voltage": self.voltage_mean,
            "crashed": self.crashed_any,
            "settled": self.settled,
            "segments": self.segments,
        }

    def save(self, path) -> None:
        atomic_savez(path, theta=self.theta, target=self.target, voltage=self.voltage, crashed=self.crashed)


def _floats(x):
    return [None if not math.isfinite(v) else round(float(v), 6) for v in np.asarray(x).tolist()]


def run_device_eval(
    device: Device,
    env_params,
    policy: NumpyPolicy,
    iteration: int | None = None,
    seed: int = 0,
    require_settled: bool = False,
) -> DeviceEval:
    """Evaluate ``policy`` on the profile with ``env_params``' scaling (module docstring).

    ``require_settled``: a beam that does not come to rest near 0 deg at 0 V before the profile
    is a :class:`~aero_jax.hardware.backend.RecoveryLimitExceeded` (the ``eval`` command: a beam
    held still while its encoder was zeroed used to log one settle timeout, then drive 73 periods
    at the end stop, exit 0); in training the evaluation records ``settled`` and goes on.
    Leaves the device paused (0 V, amplifier disabled)."""
    ep = evaluation.eval_params(env_params)
    env = HostEnv(device, ep, seed=seed)  # the profile draws no randomness; seed for form's sake
    if not device.enabled:
        device.resume()
    device.ticker.new_phase()
    settled = device.settle("settle", mode="rest")
    if require_settled and not settled:
        raise RecoveryLimitExceeded(
            f"the beam did not come to rest near 0 deg at 0 V within {device.safety.settle_timeout_steps} periods "
            f"before the profile (last reading {math.degrees(device.theta):.1f} deg): the zero disagrees with the "
            f"beam's rest pose (a beam held or moving when it was zeroed?); the profile was not driven"
        )
    obs = env.start_episode(settle=None)
    n = evaluation.EVAL_STEPS
    theta = np.zeros(n, np.float32)
    target = np.zeros(n, np.float32)
    voltage = np.zeros(n, np.float32)
    crashed = np.zeros(n, bool)
    for t in range(n):
        target[t] = env.target
        res = env.step(policy.mean(obs), phase="eval", iteration=iteration, step=t)
        theta[t], voltage[t] = res.theta, res.voltage
        if res.terminated or res.safety_stop:
            # Crashed: the rest of the run is scored worst-case, as in the simulation; the
            # motors are already at 0 V and the run stops here.
            crashed[t:] = True
            theta[t + 1 :] = np.nan  # not run (scored worst-case; blank in the plot)
            for k in range(t + 1, n):
                target[k] = fm.profile_target(env.f, k, np)
            break
        obs = res.obs
    # Scoring below runs op-by-op JAX (a second or more the first time): with the amplifier on
    # and no reads, the HIL watchdog would expire. Pause first (0 V, amplifier off); the
    # caller resumes before it drives again.
    device.pause("scoring the evaluation")
    trace = evaluation.EvalTrace(theta=theta, target=target, voltage=voltage, crashed=crashed)
    m = jax.device_get(evaluation.metrics(trace, ep))
    seg = jax.device_get(
        evaluation.segment_metrics(trace, dt=float(ep.plant.dt), seg=int(ep.formulation.profile_segment_steps))
    )
    segments = {
        "rise_time_s": _floats(seg.rise_time),
        "overshoot_pct": _floats(seg.overshoot),
        "steady_state_error_deg": _floats(seg.steady_state_error),
    }
    return DeviceEval(
        theta=theta,
        target=target,
        voltage=voltage,
        crashed=crashed,
        deviation_deg=float(m.deviation_deg),
        voltage_mean=float(m.voltage),
        crashed_any=bool(m.crashed),
        settled=settled,
        segments=segments,
    )
