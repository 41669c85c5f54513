"""Robust aggregates against hand computations and against numbers rliable 1.2.0 computed.

The rliable numbers came from a separate environment (rliable 1.2.0, arch 7.2, pandas 2.3,
numpy 2.4, scipy 1.17) on the matrices ``X`` and ``Y`` below: ``metrics.aggregate_iqm``,
``metrics.probability_of_improvement``, ``create_performance_profile`` and
``get_interval_estimates`` (percentile intervals; 50,000 replicates for the IQM, 5,000 for the
probability of improvement, 20,000 for the profile). Bootstrap intervals differ by Monte-Carlo
error only, hence the tolerances.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import scipy.stats

from tacrl.analysis.stats import (
    iqm,
    performance_profile,
    probability_of_improvement,
    probability_of_improvement_ci,
    standardise,
    stratified_bootstrap_ci,
    top_fraction_mean,
    top_fraction_statistic,
)

# rliable's layout: runs x tasks; our strata are its tasks (the columns).
X = np.array([[1.5, 0.86, 1.65], [2.52, 0.77, 0.77], [2.58, 1.77, 0.53], [1.54, 0.54, 0.53],
              [1.24, -0.91, -0.72], [0.44, -0.01, 1.31], [0.09, -0.41, 2.47],
              [0.77, 1.07, -0.42], [0.46, 1.11, -0.15], [1.38, 0.4, 0.71]])  # fmt: skip
Y = np.array([[-0.1, 2.35, 0.49], [-0.56, 1.32, -0.72], [0.71, -1.46, -0.83], [0.7, 1.24, 0.67],
              [0.38, 0.2, -0.98], [-0.22, 0.04, 1.56], [0.84, -1.26, 0.82],
              [0.11, -0.18, 1.11], [1.53, 1.43, -0.34], [0.19, 0.83, 1.48]])  # fmt: skip


def test_iqm_is_the_mean_of_the_middle_half() -> None:
    # 8 scores: drop the 2 lowest and the 2 highest.
    assert iqm([7, 1, 100, 3, 5, -50, 4, 6]) == pytest.approx((3 + 4 + 5 + 6) / 4)
    # 10 scores: floor(10 / 4) = 2 dropped from each end (scipy's trim_mean, as rliable).
    assert iqm(range(10)) == pytest.approx(np.mean([2, 3, 4, 5, 6, 7]))
    assert iqm([3.0]) == 3.0
    with pytest.raises(ValueError):
        iqm([])


def test_top_ten_percent_mean() -> None:
    assert top_fraction_mean(range(20)) == pytest.approx((18 + 19) / 2)
    assert top_fraction_mean(range(10)) == 9.0
    assert top_fraction_mean([1.0, 5.0, 2.0]) == 5.0  # fewer than 10 runs: the best one
    assert top_fraction_mean(range(11)) == pytest.approx((9 + 10) / 2)  # ceil(1.1) = 2
    rows = np.array([[1.0, 2.0, 3.0], [9.0, 8.0, 7.0]])
    assert top_fraction_statistic(0.5)(rows).tolist() == [2.5, 8.5]


def test_matches_rliable_point_estimates() -> None:
    assert iqm(X) == pytest.approx(0.805625)
    assert iqm(Y) == pytest.approx(0.411875)
    assert probability_of_improvement(list(X.T), list(Y.T)) == pytest.approx(0.6283333333333333)
    profile = performance_profile(list(X.T), [-1.0, 0.0, 0.5, 1.0, 2.0], reps=100)
    assert profile["fraction"].tolist() == pytest.approx([1.0, 0.8, 2 / 3, 0.4, 0.1])


def test_bootstrap_intervals_match_rliable() -> None:
    x_ci = stratified_bootstrap_ci(list(X.T), reps=20_000, seed=1)
    y_ci = stratified_bootstrap_ci(list(Y.T), reps=20_000, seed=1)
    assert (x_ci.low, x_ci.high) == pytest.approx((0.484375, 1.099375), abs=0.02)
    assert (y_ci.low, y_ci.high) == pytest.approx((0.02375, 0.790625), abs=0.02)
    poi = probability_of_improvement_ci(list(X.T), list(Y.T), reps=5000, seed=1)
    assert (poi.low, poi.high) == pytest.approx((0.49, 0.7633333), abs=0.02)
    profile = performance_profile(list(X.T), [-1.0, 0.0, 0.5, 1.0, 2.0], reps=20_000, seed=1)
    assert profile["low"].tolist() == pytest.approx([1.0, 2 / 3, 0.5, 7 / 30, 0.0], abs=0.034)
    assert profile["high"].tolist() == pytest.approx([1.0, 14 / 15, 5 / 6, 17 / 30, 0.2], abs=0.034)


def test_bootstrap_is_seeded_and_contains_the_estimate() -> None:
    strata = [np.arange(12.0), np.arange(5.0) * 3]
    first = stratified_bootstrap_ci(strata, reps=500, seed=7)
    assert first == stratified_bootstrap_ci(strata, reps=500, seed=7)
    assert first != stratified_bootstrap_ci(strata, reps=500, seed=8)
    assert first.estimate == pytest.approx(iqm(np.concatenate(strata)))
    assert first.low <= first.estimate <= first.high
    assert first.low < first.high
    # A stratum resampled within itself: one constant stratum per method gives no spread.
    constant = stratified_bootstrap_ci([[2.0, 2.0, 2.0]], reps=100)
    assert (constant.low, constant.estimate, constant.high) == (2.0, 2.0, 2.0)


def test_probability_of_improvement_by_hand() -> None:
    # Every run of X beats every run of Y.
    assert probability_of_improvement([[3, 4]], [[1, 2]]) == 1.0
    assert probability_of_improvement([[1, 2]], [[3, 4]]) == 0.0
    # Pairs (x, y): (1,1) tie 0.5, (1,2) 0, (3,1) 1, (3,2) 1 -> 2.5 / 4.
    assert probability_of_improvement([[1, 3]], [[1, 2]]) == pytest.approx(0.625)
    # Identical samples: 0.5, and P(X > Y) + P(Y > X) = 1.
    assert probability_of_improvement([[1, 2, 3]], [[1, 2, 3]]) == 0.5
    # Averaged over the strata both have runs in (the middle one is X's only).
    assert probability_of_improvement([[3], [9], [0]], [[1], [], [5]]) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="no stratum"):
        probability_of_improvement([[1.0], []], [[], [2.0]])


def test_probability_of_improvement_is_mann_whitney_u() -> None:
    rng = np.random.default_rng(3)
    x, y = rng.integers(0, 5, size=9).astype(float), rng.integers(0, 5, size=6).astype(float)
    u = scipy.stats.mannwhitneyu(x, y, alternative="greater").statistic
    assert probability_of_improvement([x], [y]) == pytest.approx(u / (9 * 6))
    assert probability_of_improvement([x], [y]) + probability_of_improvement(
        [y], [x]
    ) == pytest.approx(1.0)


def test_standardise_within_each_setting() -> None:
    table = pd.DataFrame(
        {
            "steps": [100, 100, 100, 200, 200, 300],
            "dims": [2, 2, 2, 2, 2, 2],
            "score": [1.0, 2.0, 3.0, 10.0, 30.0, 7.0],
        }
    )
    z = standardise(table, ["score"], ["steps", "dims"])["score"]
    sd = np.sqrt(2 / 3)  # population std of 1, 2, 3
    assert z.tolist()[:3] == pytest.approx([-1 / sd, 0.0, 1 / sd])
    assert z.tolist()[3:5] == pytest.approx([-1.0, 1.0])  # 10, 30: mean 20, std 10
    assert z.iloc[5] == 0.0  # a setting with one run (no spread) standardises to 0
    with_nan = table.assign(score=[1.0, np.nan, 3.0, 10.0, 30.0, 7.0])
    z = standardise(with_nan, ["score"], ["steps"])["score"]
    assert np.isnan(z.iloc[1]) and z.iloc[0] == pytest.approx(-1.0)
