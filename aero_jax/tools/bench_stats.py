"""Medians and 95 % intervals of timings measured in interleaved rounds.

A shared 2-core VM drifts by tens of percent between minutes, so a benchmark here runs every
compared setting once per round (A B C, A B C, ...) and ranks by what the rounds say:

* :func:`summary`: the median of one row's rounds and a percentile-bootstrap 95 % interval of
  that median (resampling the rounds with replacement);
* :func:`paired_ratio`: the ratio of two rows measured in the same rounds, from the ratio of
  each round's pair (the drift of a round falls on both of its members alike), with the same
  bootstrap interval of its median;
* :func:`distinguishable`: whether a ratio's interval excludes 1.

With 3 rounds the bootstrap interval of a median is the range of the rounds (the median of 3
draws is the least value with probability 7/27 > 2.5 %): a wide, honest interval. More rounds
narrow it. The resampling is :func:`aero_jax.stats.bootstrap_ci`'s, seeded, so a report renders
the same from the same timings.
"""

from __future__ import annotations

import numpy as np

from aero_jax import stats

LEVEL = stats.LEVEL


def median_interval(samples, level: float = LEVEL) -> tuple[float, float, float]:
    """``(median, low, high)`` of ``samples`` (one value per round): the median and the
    percentile-bootstrap ``level`` interval of the median, :func:`aero_jax.stats.bootstrap_ci`'s
    (the project's one bootstrap: its resamples and its seed). One sample: ``(x, x, x)``."""
    x = np.asarray(samples, float)
    if x.size == 0:
        raise ValueError("no samples")
    low, high = stats.bootstrap_ci(x, np.median, level=level)
    return float(np.median(x)), low, high


def summary(samples) -> dict:
    """``{"median", "low", "high", "rounds"}`` of one row's per-round values."""
    med, low, high = median_interval(samples)
    return {"median": med, "low": low, "high": high, "rounds": len(samples)}


def paired_ratio(numerator, denominator) -> dict:
    """:func:`summary` of ``numerator[i] / denominator[i]`` over the rounds both rows have (the
    same round index: measured next to each other)."""
    n = min(len(numerator), len(denominator))
    if n == 0:
        raise ValueError("no paired rounds")
    return summary([float(a) / float(b) for a, b in zip(numerator[:n], denominator[:n])])


def distinguishable(ratio: dict) -> bool:
    """Whether a :func:`paired_ratio` tells its two rows apart: its interval excludes 1."""
    return ratio["low"] > 1.0 or ratio["high"] < 1.0


def fmt(s: dict, digits: int = 3, suffix: str = "") -> str:
    """``median [low, high]`` of a :func:`summary`."""
    return f"{s['median']:.{digits}f}{suffix} [{s['low']:.{digits}f}, {s['high']:.{digits}f}]"
