"""Uniform random permutations of ``range(n)`` by single-operand integer sorts.

SB3 draws a fresh permutation of the rollout for every epoch (``torch.randperm``). In JAX,
``jax.random.permutation`` sorts random 32-bit keys *with the indices as a second operand*
(``lax.sort_key_val``), in ``ceil(3 ln n / ln(2^32 - 1))`` rounds. XLA CPU sorts two operands
through a generic comparator, about 5x slower than one integer operand (measured here: 36 ms
against 7 ms for 75 rows of 2,048). Vmapped over the runs, those sorts were about a third of
the PPO update.

:func:`permutation` runs the same algorithm with one operand: each key carries the element's
current position in its low ``ceil(log2 n)`` bits and ``32 - ceil(log2 n)`` random bits above
them, so sorting the keys is a *stable* sort by the random bits, and the position is read back
from the low bits. ``r`` stable rounds with ``b`` random bits each are one sort by a
``r b``-bit key (least significant round first, as in a radix sort), so the result is a
perfectly uniform permutation whenever those concatenated keys are distinct; the number of
rounds follows ``jax.random.permutation``'s own criterion with ``b`` bits instead of 32
(2 rounds of 21 bits for n = 2,048: a tie anywhere in a permutation has probability about
n^2 / 2^43 = 5e-7, and a tie only leaves two elements in their previous order).

The permutation differs from ``jax.random.permutation(key, n)`` for the same key (different
bits are used), not in distribution.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np


def index_bits(n: int) -> int:
    """Bits that hold a position in ``range(n)``."""
    return max(1, (n - 1).bit_length())


def num_rounds(n: int) -> int:
    """``jax.random.permutation``'s round count (exponent 3) for keys of ``32 - index_bits(n)``
    random bits."""
    key_bits = 32 - index_bits(n)
    return max(1, math.ceil(3 * math.log(max(1, n)) / math.log(2.0**key_bits - 1)))


def permutation(key: jax.Array, n: int) -> jax.Array:
    """A uniform random permutation ``[n]`` (int32) of ``range(n)``; ``n < 2**24``."""
    if not 1 <= n < 2**24:
        raise ValueError(f"permutation: n must be in [1, 2**24), got {n}")
    bits = index_bits(n)
    low = jnp.uint32((1 << bits) - 1)
    position = jnp.arange(n, dtype=jnp.uint32)
    x = jnp.arange(n, dtype=jnp.int32)
    for _ in range(num_rounds(n)):
        key, subkey = jax.random.split(key)
        random_high = jax.random.bits(subkey, (n,), jnp.uint32) & ~low
        order = jnp.sort(random_high | position) & low  # stable: ties keep their position
        x = x[order.astype(jnp.int32)]
    return x


def permutation_reference(random_bits: list[np.ndarray], n: int) -> np.ndarray:
    """numpy reference of the same algorithm from the rounds' raw uint32 draws (tests):
    a stable argsort by the high bits, round after round."""
    bits = index_bits(n)
    x = np.arange(n)
    for r in random_bits:
        order = np.argsort(np.asarray(r, np.uint64) >> bits, kind="stable")
        x = x[order]
    return x
