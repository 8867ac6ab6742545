"""Confidence intervals: Wilson against its textbook values, the bootstrap against the normal
interval it approaches, paired differences against hand-built pairs."""
import numpy as np
import pytest

from experiments.studies import stats
def test_wilson_matches_published_values():
    # Newcombe (1998), Table I: 81/263 -> 0.2553 to 0.3662; 15/148 -> 0.0624 to 0.1605
    _, lo, hi = stats.proportion_ci([1] * 81 + [0] * 182)
    assert (round(lo, 4), round(hi, 4)) == (0.2553, 0.3662)
    _, lo, hi = stats.proportion_ci([1] * 15 + [0] * 133)
    assert (round(lo, 4), round(hi, 4)) == (0.0624, 0.1605)


def test_wilson_stays_in_unit_interval_and_handles_edges():
    p, lo, hi = stats.proportion_ci([1] * 10)
    assert p == 1.0 and hi == 1.0 and 0.65 < lo < 0.75  # 10/10: 0.7225
    p, lo, hi = stats.proportion_ci([0] * 10)
    assert p == 0.0 and lo == 0.0 and 0.25 < hi < 0.3
    assert all(np.isnan(stats.proportion_ci([])))
    with pytest.raises(ValueError):
        stats.proportion_ci([1, 0], level=1.5)


def test_bootstrap_approaches_normal_interval():
    x = np.random.default_rng(3).gamma(2.0, 0.2, 2000)
    m, lo, hi = stats.mean_ci(x, resamples=4000)
    se = x.std(ddof=1) / np.sqrt(x.size)
    assert m == pytest.approx(x.mean())
    assert lo == pytest.approx(m - 1.96 * se, abs=0.2 * se)
    assert hi == pytest.approx(m + 1.96 * se, abs=0.2 * se)
    assert stats.mean_ci(x, resamples=500, seed=1) == stats.mean_ci(x, resamples=500, seed=1)


def test_paired_difference_sees_what_unpaired_misses():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, 400)  # wide spread between episodes...
    b = a + 0.02 + rng.normal(0, 0.01, 400)  # ...and a small, consistent gain
    d = stats.paired_difference(a, b, resamples=2000)
    assert d["low"] > 0.0 and d["mean"] == pytest.approx(np.mean(b - a))
    assert d["wins"] + d["losses"] <= 400 and d["wins"] > 350
    _, lo_a, hi_a = stats.mean_ci(a, resamples=2000)
    _, lo_b, _ = stats.mean_ci(b, resamples=2000)
    assert lo_b < hi_a  # the unpaired intervals overlap
    with pytest.raises(ValueError):
        stats.paired_difference(a, b[:10])


def _cluster_reference(values, clusters, picks):
    """The ratio estimator per resample in plain loops: every episode of every drawn house."""
    labels = sorted(set(map(str, clusters)))
    means = []
    for row in picks:
        total = count = 0.0
        for h in row:
            for v, c in zip(values, clusters):
                if str(c) == labels[h]:
                    total += v
                    count += 1
        means.append(total / count)
    return np.array(means)


def test_cluster_bootstrap_matches_a_plain_reference():
    """Houses of different sizes and labels: the interval is the reference's percentiles over
    the same draws of houses."""
    rng = np.random.default_rng(3)
    clusters = np.repeat([f"val/house_{k:05d}" for k in (7, 2, 11, 3, 5)], [1, 4, 2, 6, 3])
    values = rng.uniform(0, 1, clusters.size)
    picks = np.random.default_rng(0).integers(0, 5, (400, 5))
    ref = np.percentile(_cluster_reference(values, clusters, picks), [2.5, 97.5])
    mean, lo, hi = stats.cluster_mean_ci(values, clusters, resamples=400, seed=0)
    assert mean == pytest.approx(values.mean())
    assert (lo, hi) == pytest.approx(tuple(ref))


def test_cluster_intervals_widen_when_houses_decide_the_outcome():
    """20 houses of 10 episodes, each house all successes or all failures: the episodes are 20
    observations, not 200, and the clustered interval is about sqrt(10) times Wilson's."""
    outcome = np.repeat(np.arange(20) % 2, 10).astype(float)
    houses = np.repeat(np.arange(20), 10)
    _, w_lo, w_hi = stats.proportion_ci(outcome)
    _, c_lo, c_hi = stats.cluster_mean_ci(outcome, houses)
    assert (c_hi - c_lo) > 2.5 * (w_hi - w_lo)
    d = stats.cluster_paired_difference(np.zeros(200), outcome, houses)
    assert d["clusters"] == 20 and d["n"] == 200 and d["mean"] == pytest.approx(0.5)
    assert d["low"] < 0.35 and d["wins"] == 100 and d["losses"] == 0
    with pytest.raises(ValueError):
        stats.cluster_paired_difference(np.zeros(3), np.zeros(3), [0, 1])
