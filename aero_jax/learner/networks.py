"""SB3's default actor-critic for a 1-D Box action: two separate tanh MLPs and a free log-std.

``stable_baselines3/common/policies.py`` (ActorCriticPolicy, ortho_init=True): hidden layers
orthogonal with gain sqrt(2), the action head with gain 0.01, the value head with gain 1, all
biases 0; ``log_std`` a parameter initialised to ``log_std_init`` (0.0: std 1 in action units).
"""

from __future__ import annotations

import math
from typing import Sequence

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp


def orthogonal(scale: float = 1.0):
    """Orthogonal initializer (torch ``nn.init.orthogonal_`` / flax ``orthogonal``), in plain
    jnp ops.

    Same distribution as flax's: the Q of the QR of a Gaussian with diag(R) > 0, taken from the
    tall orientation and transposed for a wide kernel. Computed by Gram-Schmidt with one
    re-orthogonalisation pass instead of LAPACK's QR, because on jax 0.10.2 CPU a LAPACK
    custom call in the same program as the training scan deadlocks once about 20 runs are
    vmapped (seen here: ``jit(vmap(train))`` never returns).
    """

    def init(key, shape, dtype=jnp.float32):
        n_rows, n_cols = shape
        m, n = max(n_rows, n_cols), min(n_rows, n_cols)
        a = jax.random.normal(key, (m, n), jnp.float32)

        def add_column(j, q):
            v = a[:, j]
            for _ in range(2):  # CGS2: the second pass restores orthogonality to float32 eps
                v = v - q @ (q.T @ v)  # columns >= j of q are still 0 and project nothing
            return q.at[:, j].set(v / jnp.linalg.norm(v))

        # A loop, not a Python unroll: 64 unrolled columns under vmap took minutes to compile.
        q = jax.lax.fori_loop(0, n, add_column, jnp.zeros((m, n), jnp.float32))
        q = q if n_rows >= n_cols else q.T
        return (scale * q).astype(dtype)

    return init


class MLP(nn.Module):
    """tanh MLP with orthogonal init; ``head_gain`` scales the last (linear) layer."""

    hidden: Sequence[int]
    out: int
    head_gain: float

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.tanh(nn.Dense(width, kernel_init=orthogonal(math.sqrt(2.0)), bias_init=nn.initializers.zeros)(x))
        return nn.Dense(self.out, kernel_init=orthogonal(self.head_gain), bias_init=nn.initializers.zeros)(x)


def init_policy(key: jax.Array, hidden: Sequence[int], obs_dim: int = 3, act_dim: int = 1, log_std_init=0.0) -> dict:
    """Parameters ``{"actor", "critic", "log_std" [act_dim]}`` initialised as SB3 does."""
    k_actor, k_critic = jax.random.split(key)
    dummy = jnp.zeros((obs_dim,), jnp.float32)
    actor = MLP(tuple(hidden), act_dim, 0.01).init(k_actor, dummy)["params"]
    critic = MLP(tuple(hidden), 1, 1.0).init(k_critic, dummy)["params"]
    log_std = jnp.full((act_dim,), log_std_init, jnp.float32)
    return {"actor": actor, "critic": critic, "log_std": log_std}


@jax.custom_vjp
def dense(x, kernel, bias):
    """``x @ kernel + bias`` for ``x [..., n_in]``, ``kernel [n_in, n_out]``, ``bias [n_out]``.

    The same function and the same gradient as autodiff gives (a test checks both); only the
    layout of the weight gradient's matmul differs. Autodiff computes ``dW = x^T g`` as a dot
    that contracts the leading (sample) axis of both operands, which XLA CPU sends to Eigen
    instead of its faster YNNPACK kernels; keeping ``x^T`` from the forward pass (behind an
    optimization barrier, so that XLA does not fold the transpose back into the dot) makes it
    a plain matmul. See README, "Performance".
    """
    return x @ kernel + bias


def _dense_fwd(x, kernel, bias):
    x2 = x.reshape(-1, x.shape[-1])  # [samples, n_in]; the leading axes are samples
    xt = jax.lax.optimization_barrier(x2.T)
    return x @ kernel + bias, (xt, kernel)


def _dense_bwd(res, g):
    xt, kernel = res
    g2 = g.reshape(-1, g.shape[-1])  # [samples, n_out]
    dx = (g2 @ kernel.T).reshape(g.shape[:-1] + kernel.shape[:1])  # x's shape
    return dx, xt @ g2, jnp.sum(g2, axis=0)


dense.defvjp(_dense_fwd, _dense_bwd)


@jax.custom_vjp
def dense_bf16(x, kernel, bias):
    """:func:`dense` with bfloat16 operands and float32 accumulation (``precision = "bf16"``).

    The parameters, their gradients and Adam's state stay float32; only the three matmuls of
    the layer (forward, dx, dW) read bf16 copies: the kernel cast once per call (once per
    minibatch step), the activations once in the forward pass and kept for the backward dots.
    On CPUs with AMX (and GPUs' tensor cores) bf16 dots with f32 accumulation are several
    times faster than f32 ones; where the cast happens matters (``bench.md``).
    """
    return _bf16_dot(x, kernel) + bias


def _bf16_dot(a, b):
    return jnp.matmul(a.astype(jnp.bfloat16), b.astype(jnp.bfloat16), preferred_element_type=jnp.float32)


def _dense_bf16_fwd(x, kernel, bias):
    xb, kb = x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16)
    xt = jax.lax.optimization_barrier(xb.reshape(-1, x.shape[-1]).T)
    return jnp.matmul(xb, kb, preferred_element_type=jnp.float32) + bias, (xt, kb)


def _dense_bf16_bwd(res, g):
    xt, kb = res
    g2 = g.reshape(-1, g.shape[-1]).astype(jnp.bfloat16)
    dx = jnp.matmul(g2, kb.T, preferred_element_type=jnp.float32).reshape(g.shape[:-1] + kb.shape[:1])
    dw = jnp.matmul(xt, g2, preferred_element_type=jnp.float32)
    return dx, dw, jnp.sum(g, axis=tuple(range(g.ndim - 1)))


dense_bf16.defvjp(_dense_bf16_fwd, _dense_bf16_bwd)

PRECISIONS = ("f32", "bf16")
"""Matmul precisions of the hidden layers: float32 (SB3's numbers), or bf16 operands with f32
accumulation."""


def _dense_stack(layers: dict, x, precision: str = "f32"):
    """Same function as ``MLP.apply`` (a test checks it), written out so that the matmul
    layout stays in our hands for the batched-runs performance work. Apply the Dense_0..Dense_n of
    an :class:`MLP` params dict: tanh between, linear head."""
    n = len(layers)
    for i in range(n):
        layer = layers[f"Dense_{i}"]
        if 0 < i < n - 1:
            # Hidden-to-hidden (64 x 64): the YNNPACK weight gradient saves more than the
            # transpose of x costs. For the 3-input layer and the 1-output heads it does not
            # (measured: 15 % faster update with this layer alone, slower with all layers).
            x = (dense_bf16 if precision == "bf16" else dense)(x, layer["kernel"], layer["bias"])
        else:
            x = x @ layer["kernel"] + layer["bias"]
        if i < n - 1:
            x = jnp.tanh(x)
    return x


def action_mean(params: dict, obs, precision: str = "f32"):
    """Gaussian mean ``[..., act_dim]`` for observations ``[..., obs_dim]``."""
    return _dense_stack(params["actor"], obs, precision)


def value(params: dict, obs, precision: str = "f32"):
    """State value ``[...]`` for observations ``[..., obs_dim]``."""
    return _dense_stack(params["critic"], obs, precision)[..., 0]


def gaussian(params: dict, mean) -> distrax.Normal:
    """The policy's Gaussian around ``mean [..., act_dim]`` with the free std (no squashing)."""
    return distrax.Normal(mean, jnp.broadcast_to(jnp.exp(params["log_std"]), mean.shape))


def log_prob(params: dict, mean, action):
    """log pi(action) ``[...]``, summed over action dims as SB3's DiagGaussianDistribution."""
    return jnp.sum(gaussian(params, mean).log_prob(action), axis=-1)


def entropy(params: dict, mean):
    """Entropy ``[...]`` summed over action dims."""
    return jnp.sum(gaussian(params, mean).entropy(), axis=-1)
