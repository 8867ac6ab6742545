"""Confidence intervals for per-episode metrics (host side, NumPy and the standard library).

SR is a proportion: its interval is Wilson's score interval, which stays inside [0, 1] and keeps
its coverage at the few hundred episodes of a benchmark split. SPL and the other per-episode
means have no closed form worth trusting (a spike at 0 and a spread above): their intervals are
percentile bootstraps over episodes. A paired difference resamples episodes, not runs, so two
methods on the same episodes are compared on what differs between them.

Episodes of one house are not independent (its layout makes them all easy or all hard), so
intervals that claim to hold for new houses resample houses: ``cluster_mean_ci`` and
``cluster_paired_difference`` draw houses with replacement and take the mean over all the
episodes of the drawn houses (the ratio estimator, for houses with different episode counts).
"""
from __future__ import annotations

import statistics

import numpy as np

LEVEL = 0.95
RESAMPLES = 10_000


def _z(level: float) -> float:
    if not 0.0 < level < 1.0:
        raise ValueError(f"confidence level {level} is not in (0, 1)")
    return statistics.NormalDist().inv_cdf(0.5 + level / 2)


def proportion_ci(outcomes, level: float = LEVEL) -> tuple[float, float, float]:
    """(rate, low, high) of 0/1 ``outcomes`` (n,): Wilson's score interval at ``level``.

    NaNs for no outcomes."""
    x = np.asarray(outcomes, np.float64)
    n = x.size
    if n == 0:
        return (float("nan"),) * 3
    p, z = x.mean(), _z(level)
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # at p = 0 (1) the low (high) bound is 0 (1) exactly, which rounding misses by 1e-17
    lo = 0.0 if p == 0.0 else max(0.0, centre - half)
    hi = 1.0 if p == 1.0 else min(1.0, centre + half)
    return float(p), float(lo), float(hi)


def _bootstrap_means(x: np.ndarray, resamples: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # resampled in blocks: (resamples, n) indices at once would be GBs for long runs
    means = np.empty(resamples)
    block = max(1, 2_000_000 // max(1, x.size))
    for lo in range(0, resamples, block):
        hi = min(resamples, lo + block)
        means[lo:hi] = x[rng.integers(0, x.size, (hi - lo, x.size))].mean(1)
    return means


def mean_ci(values, level: float = LEVEL, resamples: int = RESAMPLES,
            seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high) of ``values`` (n,): percentile bootstrap over the n values.

    Deterministic for a ``seed``. NaNs for no values; a single value is its own interval."""
    x = np.asarray(values, np.float64)
    if x.size == 0:
        return (float("nan"),) * 3
    means = _bootstrap_means(x, resamples, seed)
    tail = (1 - level) / 2 * 100
    lo, hi = np.percentile(means, [tail, 100 - tail])
    return float(x.mean()), float(lo), float(hi)


def paired_difference(a, b, level: float = LEVEL, resamples: int = RESAMPLES,
                      seed: int = 0) -> dict:
    """b - a on the same episodes: a (n,) and b (n,) are one metric per episode, row i of both
    the same episode. Returns {"n", "mean", "low", "high", "wins", "losses"}: the mean per-episode
    difference with its bootstrap interval, and the episodes where b is above / below a."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired metrics need equal 1-D shapes, got {a.shape} and {b.shape}")
    mean, lo, hi = mean_ci(b - a, level, resamples, seed)
    return dict(n=int(a.size), mean=mean, low=lo, high=hi, wins=int((b > a).sum()),
                losses=int((b < a).sum()))


def _cluster_sums(values: np.ndarray, clusters) -> tuple[np.ndarray, np.ndarray]:
    """Per cluster (in sorted label order): the values' sum and count."""
    _, idx = np.unique(np.asarray(clusters).astype(str), return_inverse=True)
    return np.bincount(idx, weights=values), np.bincount(idx).astype(np.float64)


def cluster_mean_ci(values, clusters, level: float = LEVEL, resamples: int = RESAMPLES,
                    seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high) of ``values`` (n,) whose episodes belong to ``clusters`` (n,) labels
    (houses): percentile bootstrap over clusters, each resample the mean over every episode of
    the clusters drawn (with replacement, as many as there are). Deterministic for a ``seed``;
    NaNs for no values."""
    x = np.asarray(values, np.float64)
    if x.size == 0:
        return (float("nan"),) * 3
    sums, counts = _cluster_sums(x, clusters)
    rng = np.random.default_rng(seed)
    k = sums.size
    means = np.empty(resamples)
    block = max(1, 2_000_000 // k)
    for lo in range(0, resamples, block):
        hi = min(resamples, lo + block)
        pick = rng.integers(0, k, (hi - lo, k))
        means[lo:hi] = sums[pick].sum(1) / counts[pick].sum(1)
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(means, [tail, 100 - tail])
    return float(x.mean()), float(low), float(high)


def cluster_paired_difference(a, b, clusters, level: float = LEVEL,
                              resamples: int = RESAMPLES, seed: int = 0) -> dict:
    """``paired_difference`` with its interval from ``cluster_mean_ci`` over the houses the
    episodes belong to: {"n", "clusters", "mean", "low", "high", "wins", "losses"}."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1 or np.shape(clusters) != a.shape:
        raise ValueError(f"paired metrics need equal 1-D shapes, got {a.shape}, {b.shape} and "
                         f"{np.shape(clusters)} clusters")
    mean, lo, hi = cluster_mean_ci(b - a, clusters, level, resamples, seed)
    return dict(n=int(a.size), clusters=int(np.unique(np.asarray(clusters).astype(str)).size),
                mean=mean, low=lo, high=hi, wins=int((b > a).sum()),
                losses=int((b < a).sum()))
