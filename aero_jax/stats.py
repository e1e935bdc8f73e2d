"""Statistics over seeds: intervals, tests and aggregates for the study's tables and readings.

The paper's z (:func:`aero_jax.sweep.report.z_score`) is an effect size: it does not grow with
the number of seeds, so it says how far apart two arms are relative to their spread, not how
sure we are that they differ. This module holds what does depend on the number of runs:

- :func:`bootstrap_ci`: a percentile bootstrap interval of a statistic over seeds (resampling
  the runs with replacement; with one task this is rliable's stratified bootstrap);
- :func:`wilson`: the Wilson score interval of a success rate k of n;
- :func:`welch_p`, :func:`permutation_p`, :func:`fisher_p`: two-sided tests of a difference
  (means with unequal variances; means with few or skewed runs; two success rates);
- :func:`iqm` (the interquartile mean, Agarwal et al. 2021) and :func:`probability_of_improvement`.

Every random draw comes from a fixed seed (:data:`SEED`), so a table rendered twice from the same
runs is the same text. ``tests/test_stats.py`` checks each function against scipy, rliable and
hand-worked cases. It imports nothing of aero_jax (a floor of its own, like ``config``); scipy is
a dependency of jax.
"""

from __future__ import annotations

import math
from itertools import combinations

import numpy as np

LEVEL = 0.95
"""Confidence level of every interval."""
REPS = 10_000
"""Bootstrap resamples (the field's usual 10^4; rliable's default is 2,000)."""
SEED = 0
"""Seed of every resampling, so that a rendering is reproducible."""
EXACT_LIMIT = 20_000
"""An exact permutation test enumerates at most this many splits; above it, Monte Carlo."""
FEW = 5
"""Below this many runs on either side a difference of means is tested by permutation, not Welch."""


def _finite(x) -> np.ndarray:
    x = np.asarray(x, dtype=float).ravel()
    return x[np.isfinite(x)]


def bootstrap_ci(x, statistic=np.mean, level: float = LEVEL, reps: int = REPS, seed: int = SEED) -> tuple[float, float]:
    """The percentile bootstrap interval ``(low, high)`` of ``statistic`` over the runs ``x [n]``.

    ``statistic`` maps ``[reps, n] -> [reps]`` along ``axis=1`` (``np.mean``, :func:`iqm`...).
    NaN where ``x`` has no finite value; a single run gives ``(x, x)`` (no spread to resample).
    """
    x = _finite(x)
    if x.size == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    draws = x[rng.integers(0, x.size, size=(reps, x.size))]
    values = statistic(draws, axis=1)
    alpha = (1 - level) / 2
    lo, hi = np.quantile(values, [alpha, 1 - alpha])
    return float(lo), float(hi)


def iqm(x, axis=None):
    """The interquartile mean: the mean of the middle 50 % of the runs (25 % trimmed from each
    end, as ``scipy.stats.trim_mean(x, 0.25)`` and rliable's ``aggregate_iqm``)."""
    from scipy.stats import trim_mean

    return trim_mean(np.asarray(x, dtype=float), 0.25, axis=axis)


def wilson(k: int, n: int, level: float = LEVEL) -> tuple[float, float]:
    """The Wilson score interval of a success rate ``k / n``: centre (k + z²/2)/(n + z²),
    half-width z sqrt(k(n-k)/n + z²/4)/(n + z²). 10 of 10 gives about 0.72-1.0."""
    if n <= 0:
        return math.nan, math.nan
    z = _z_quantile(level)
    centre = (k + z * z / 2) / (n + z * z)
    half = z * math.sqrt(k * (n - k) / n + z * z / 4) / (n + z * z)
    return max(0.0, centre - half), min(1.0, centre + half)


def _z_quantile(level: float) -> float:
    from scipy.stats import norm

    return float(norm.ppf(1 - (1 - level) / 2))


def welch_p(a, b) -> float:
    """Two-sided p of Welch's t test (unequal variances) on the means of ``a`` and ``b``; NaN
    with fewer than two runs on a side or no spread on either."""
    a, b = _finite(a), _finite(b)
    if min(a.size, b.size) < 2 or (np.ptp(a) == 0 and np.ptp(b) == 0):
        return math.nan
    import warnings

    from scipy.stats import ttest_ind

    with warnings.catch_warnings():  # near-constant runs (a saturated voltage): the p is still defined
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(ttest_ind(a, b, equal_var=False).pvalue)


def permutation_p(a, b, reps: int = REPS, seed: int = SEED) -> float:
    """Two-sided p of a permutation test of the difference of means of ``a`` and ``b``: the share
    of relabellings of the pooled runs whose |difference| is at least the observed one. Exact
    (every split) up to :data:`EXACT_LIMIT` splits, else ``reps`` random ones (the observed split
    counted, so p >= 1/(reps+1)). NaN with an empty side. 3 against 3 cannot go below 0.1."""
    a, b = _finite(a), _finite(b)
    if a.size == 0 or b.size == 0:
        return math.nan
    pooled = np.concatenate([a, b])
    n, total = a.size, pooled.size
    observed = abs(a.mean() - b.mean())
    tol = 1e-12 * max(1.0, float(np.abs(pooled).max()))
    if math.comb(total, n) <= EXACT_LIMIT:
        idx = np.array(list(combinations(range(total), n)))
        mask = np.zeros((len(idx), total), bool)
        np.put_along_axis(mask, idx, True, axis=1)
    else:
        rng = np.random.default_rng(seed)
        order = np.argsort(rng.random((reps, total)), axis=1)
        mask = np.zeros((reps, total), bool)
        np.put_along_axis(mask, order[:, :n], True, axis=1)
    s = pooled.sum()
    sa = mask @ pooled
    diff = np.abs(sa / n - (s - sa) / (total - n))
    hits = np.count_nonzero(diff >= observed - tol)
    if math.comb(total, n) <= EXACT_LIMIT:
        return float(hits / len(mask))
    return float((hits + 1) / (reps + 1))


def fisher_p(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided p of Fisher's exact test of two success rates ``k1/n1`` and ``k2/n2``."""
    if n1 <= 0 or n2 <= 0:
        return math.nan
    from scipy.stats import fisher_exact

    return float(fisher_exact([[k1, n1 - k1], [k2, n2 - k2]]).pvalue)


def difference_p(a, b) -> tuple[float, str]:
    """``(p, test)`` of the difference of the means of ``a`` and ``b``: Welch's t when both sides
    hold at least :data:`FEW` runs, else a permutation test; ``(nan, "")`` when neither applies
    (an empty side, or one run against one)."""
    a, b = _finite(a), _finite(b)
    if min(a.size, b.size) >= FEW:
        return welch_p(a, b), "Welch"
    if min(a.size, b.size) >= 1 and a.size + b.size >= 3:
        return permutation_p(a, b), "permutation"
    return math.nan, ""


def probability_of_improvement(x, y, lower_is_better: bool = True) -> float:
    """P(a run of ``x`` beats a run of ``y``), ties counted half: the Mann-Whitney U over
    ``n_x n_y`` (rliable's ``probability_of_improvement`` for higher-is-better scores)."""
    x, y = _finite(x), _finite(y)
    if x.size == 0 or y.size == 0:
        return math.nan
    if lower_is_better:
        x, y = -x, -y
    greater = (x[:, None] > y[None, :]).sum()
    ties = (x[:, None] == y[None, :]).sum()
    return float((greater + 0.5 * ties) / (x.size * y.size))


def format_p(p: float) -> str:
    """A p value as a reading writes it: ``p = 0.026``, ``p < 0.001``, ``n/a``."""
    if p is None or not np.isfinite(p):
        return "n/a"
    return "p < 0.001" if p < 0.001 else f"p = {p:.2g}" if p < 0.1 else f"p = {p:.2f}"
