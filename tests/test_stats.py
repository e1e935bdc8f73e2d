"""aero_jax.stats against hand-worked cases, scipy and rliable (the field's reference library)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from aero_jax import stats


def test_wilson_matches_the_hand_worked_intervals():
    # z = 1.959964: 7 of 10 -> centre (7 + 1.92073) / 13.84146 = 0.64449, half-width
    # 1.959964 sqrt(2.1 + 0.96037) / 13.84146 = 0.24772.
    lo, hi = stats.wilson(7, 10)
    assert lo == pytest.approx(0.39677, abs=1e-4) and hi == pytest.approx(0.89221, abs=1e-4)
    lo, hi = stats.wilson(10, 10)  # centre 11.92073 / 13.84146 = 0.86123, half-width 0.13877
    assert lo == pytest.approx(0.72246, abs=1e-4) and hi == 1.0
    assert stats.wilson(0, 10)[0] == 0.0 and stats.wilson(0, 10)[1] == pytest.approx(1 - 0.72246, abs=1e-4)
    assert all(math.isnan(v) for v in stats.wilson(0, 0))


def test_welch_matches_the_formula_by_hand():
    a, b = np.array([2.1, 3.4, 2.9, 4.0, 3.3]), np.array([4.2, 5.0, 3.9, 4.8, 5.5, 4.1])
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    t = (a.mean() - b.mean()) / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    assert stats.welch_p(a, b) == pytest.approx(2 * sps.t.sf(abs(t), df), rel=1e-12)
    assert math.isnan(stats.welch_p([1.0], b)) and math.isnan(stats.welch_p([1.0, 1.0], [2.0, 2.0]))


def test_permutation_p_is_exact_on_small_samples():
    # 3 against 3, fully separated: of the C(6, 3) = 20 splits only the two extreme ones reach
    # |difference| 3, so p = 0.1 (the smallest a 3-seed comparison can give).
    assert stats.permutation_p([1, 2, 3], [4, 5, 6]) == pytest.approx(0.1)
    # 1 against 3 (a single success on one side): 4 splits, the observed one extreme -> 2/4.
    assert stats.permutation_p([10.0], [1.0, 2.0, 3.0]) == pytest.approx(0.25)
    a, b = [0.3, 1.9, 2.2, 0.8], [1.1, 3.5, 2.9, 4.4, 3.0]
    ref = sps.permutation_test(
        (a, b),
        lambda x, y: abs(np.mean(x) - np.mean(y)),
        permutation_type="independent",
        alternative="greater",
        n_resamples=math.inf,
    )
    assert stats.permutation_p(a, b) == pytest.approx(ref.pvalue, rel=1e-12)


def test_permutation_p_by_monte_carlo_when_the_splits_are_many():
    rng = np.random.default_rng(3)
    a, b = rng.normal(0, 1, 20), rng.normal(0.8, 1, 20)  # C(40, 20) splits: Monte Carlo
    exact_enough = sps.permutation_test(
        (a, b),
        lambda x, y: abs(np.mean(x) - np.mean(y)),
        permutation_type="independent",
        alternative="greater",
        n_resamples=50_000,
        random_state=1,
    ).pvalue
    p = stats.permutation_p(a, b)
    assert p == pytest.approx(exact_enough, abs=0.01) and p >= 1 / (stats.REPS + 1)
    assert stats.permutation_p(a, b) == p  # seeded: the same p every time


def test_fisher_matches_the_hypergeometric_sum_by_hand():
    # 10 of 10 against 7 of 10: tables by the first arm's failures f = 0..3 have probabilities
    # C(3,f) C(17,10-f) / C(20,10) = 0.10526, 0.39474, 0.39474, 0.10526; two-sided sums those
    # no more likely than the observed (f = 0): 0.21053.
    probs = [math.comb(3, f) * math.comb(17, 10 - f) / math.comb(20, 10) for f in range(4)]
    assert probs[0] == pytest.approx(0.105263, abs=1e-6)
    assert stats.fisher_p(10, 10, 7, 10) == pytest.approx(probs[0] + probs[3], rel=1e-9)
    assert stats.fisher_p(5, 10, 5, 10) == pytest.approx(1.0)


def test_bootstrap_interval_agrees_with_scipy_and_the_normal_approximation():
    rng = np.random.default_rng(7)
    x = rng.normal(3.0, 1.0, 400)
    lo, hi = stats.bootstrap_ci(x)
    half = 1.959964 * x.std(ddof=1) / math.sqrt(x.size)
    assert lo == pytest.approx(x.mean() - half, abs=0.02) and hi == pytest.approx(x.mean() + half, abs=0.02)
    small = rng.lognormal(1.0, 0.8, 10)  # skewed, 10 seeds: the table's case
    ref = sps.bootstrap((small,), np.mean, method="percentile", n_resamples=100_000, random_state=2)
    lo, hi = stats.bootstrap_ci(small)
    width = ref.confidence_interval.high - ref.confidence_interval.low
    assert (
        abs(lo - ref.confidence_interval.low) < 0.05 * width and abs(hi - ref.confidence_interval.high) < 0.05 * width
    )
    assert stats.bootstrap_ci([2.5]) == (2.5, 2.5) and stats.bootstrap_ci(small) == (lo, hi)
    assert all(math.isnan(v) for v in stats.bootstrap_ci([]))


def test_against_rliable():
    from rliable import library, metrics

    rng = np.random.default_rng(11)
    x, y = rng.lognormal(1.0, 0.5, (10, 1)), rng.lognormal(1.2, 0.5, (10, 1))
    assert stats.iqm(x) == pytest.approx(metrics.aggregate_iqm(x), rel=1e-12)
    # rliable's P(X > Y) for higher-is-better scores: ours with lower_is_better=False.
    assert stats.probability_of_improvement(x, y, lower_is_better=False) == pytest.approx(
        metrics.probability_of_improvement(x, y), rel=1e-12
    )
    _, intervals = library.get_interval_estimates(
        {"x": x}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=20_000, random_state=np.random.RandomState(0)
    )
    lo, hi = stats.bootstrap_ci(x, statistic=stats.iqm)
    (r_lo,), (r_hi,) = intervals["x"]
    assert abs(lo - r_lo) < 0.05 * (r_hi - r_lo) and abs(hi - r_hi) < 0.05 * (r_hi - r_lo)


def test_probability_of_improvement_by_hand():
    # deviations (lower is better): x beats y in 2 of 4 pairs and ties once -> (2 + 0.5) / 4
    assert stats.probability_of_improvement([1.0, 3.0], [2.0, 3.0]) == pytest.approx(0.625)
    assert stats.probability_of_improvement([1.0, 3.0], [2.0, 3.0], lower_is_better=False) == pytest.approx(0.375)


def test_difference_p_chooses_the_test_by_the_number_of_runs():
    big_a, big_b = np.arange(6.0), np.arange(6.0) + 2.5
    assert stats.difference_p(big_a, big_b) == (stats.welch_p(big_a, big_b), "Welch")
    assert stats.difference_p([1.0, 2.0], [4.0, 5.0, 6.0]) == (stats.permutation_p([1, 2], [4, 5, 6]), "permutation")
    p, test = stats.difference_p([1.0], [2.0])
    assert math.isnan(p) and test == ""


def test_format_p():
    assert [stats.format_p(p) for p in (0.026, 0.0004, 0.2, 0.0061, math.nan)] == [
        "p = 0.026",
        "p < 0.001",
        "p = 0.20",
        "p = 0.0061",
        "n/a",
    ]
