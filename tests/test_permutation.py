"""aero_jax.learner.permutation against a numpy reference of the same algorithm and against uniformity."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aero_jax.learner import permutation as pm


def _round_bits(key, n):
    """The raw uint32 draws of each round, split off the key as permutation() splits them."""
    out = []
    for _ in range(pm.num_rounds(n)):
        key, subkey = jax.random.split(key)
        out.append(np.asarray(jax.random.bits(subkey, (n,), jnp.uint32)))
    return out


@pytest.mark.parametrize("n", [1, 2, 7, 64, 2048, 3000])
def test_matches_numpy_stable_argsort(n):
    for seed in range(3):
        key = jax.random.PRNGKey(seed)
        got = np.asarray(pm.permutation(key, n))
        assert got.dtype == np.int32
        assert np.array_equal(np.sort(got), np.arange(n))
        assert np.array_equal(got, pm.permutation_reference(_round_bits(key, n), n))


def test_ties_keep_their_previous_order():
    # 21 random bits for 2,048 elements: about one tied pair per round, so the reference
    # (numpy's stable argsort) and the single-operand sort agree only if ties are stable.
    n = 2048
    ties = 0
    for seed in range(20):
        for r in _round_bits(jax.random.PRNGKey(seed), n):
            high = r >> pm.index_bits(n)
            ties += len(high) - len(np.unique(high))
    assert ties > 0  # the equality test above did exercise ties


def test_round_count_follows_jax_criterion():
    assert pm.index_bits(2048) == 11 and pm.index_bits(2049) == 12 and pm.index_bits(1) == 1
    assert pm.num_rounds(2048) == 2  # 3 * 11 bits of uniqueness need two 21-bit rounds
    assert pm.num_rounds(64) == 1


def test_uniform_over_all_permutations_of_four():
    n, draws = 4, 4800
    perms = np.asarray(
        jax.jit(jax.vmap(lambda k: pm.permutation(k, n)))(jax.random.split(jax.random.PRNGKey(0), draws))
    )
    index = {p: i for i, p in enumerate(itertools.permutations(range(n)))}
    counts = np.bincount([index[tuple(p)] for p in perms], minlength=24)
    expected = draws / 24  # 200 each, binomial std about 14
    chi2 = float(np.sum((counts - expected) ** 2 / expected))
    assert chi2 < 49.7  # the 0.999 quantile of chi-square with 23 degrees of freedom


def test_rejects_bad_size():
    with pytest.raises(ValueError, match="n must be"):
        pm.permutation(jax.random.PRNGKey(0), 0)
