"""The policy in numpy: the forward pass of ``aero_jax.learner.networks`` without JAX in the loop.

The params dict is the one :func:`aero_jax.learner.networks.init_policy` builds and
:func:`aero_jax.learner.policy_files.load_policy` returns: ``{"actor": {"Dense_0": {"kernel", "bias"},
...}, "critic": {...}, "log_std": [act_dim]}``. Each MLP is Dense_0 .. Dense_n with tanh
between and a linear head, as ``networks._dense_stack``; a test checks equality with
``networks.action_mean`` and ``networks.value``.

Why numpy: one jitted call costs tens of microseconds of dispatch, a numpy pass of this
3-64-64-1 network a few; and the real-time loop should not depend on XLA's compile cache or
thread pool while the motors are live.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def _layers(mlp: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    n = len(mlp)
    names = [f"Dense_{i}" for i in range(n)]
    if sorted(mlp) != sorted(names):
        raise ValueError(f"policy_np: expected layers {names}, got {sorted(mlp)}")
    return [(np.asarray(mlp[k]["kernel"], np.float32), np.asarray(mlp[k]["bias"], np.float32)) for k in names]


# The one numpy port of ``networks._dense_stack`` (the package's only forward pass outside JAX):
# a port and not a call, because the hardware loop stays numpy-only at run time (see the module
# docstring); tests/test_hardware_parity.py::test_numpy_policy_equals_jax holds it to networks.
def _forward(layers, x):
    for i, (kernel, bias) in enumerate(layers):
        x = x @ kernel + bias
        if i < len(layers) - 1:
            x = np.tanh(x)
    return x


class NumpyPolicy:
    """The Gaussian policy of a params dict, evaluated in float32 numpy.

    ``mean(obs [..., 3]) -> [..., act_dim]`` (SB3 ``deterministic=True`` action before the Box
    clip), ``value(obs [..., 3]) -> [...]``, ``std [act_dim]`` in action units.
    """

    def __init__(self, params: dict):
        self.actor = _layers(params["actor"])
        self.critic = _layers(params["critic"])
        self.log_std = np.asarray(params["log_std"], np.float32)
        self.std = np.exp(self.log_std)

    def mean(self, obs) -> np.ndarray:
        return _forward(self.actor, np.asarray(obs, np.float32))

    def value(self, obs) -> np.ndarray:
        return _forward(self.critic, np.asarray(obs, np.float32))[..., 0]

    def sample(self, obs, eps) -> tuple[np.ndarray, np.ndarray]:
        """``(action, mean)``: ``action = mean + std * eps`` with ``eps [act_dim]`` standard
        normal, unclipped (SB3 stores the unclipped action; the Box clip happens on the way to
        the motors)."""
        mean = self.mean(obs)
        return mean + self.std * np.asarray(eps, np.float32), mean


def to_numpy(params) -> dict:
    """A params pytree (JAX or numpy leaves) as nested dicts of float32 numpy arrays."""
    if isinstance(params, Mapping):
        return {k: to_numpy(v) for k, v in params.items()}
    return np.asarray(params, np.float32)
