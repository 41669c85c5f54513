"""Robust aggregates over runs, as rliable (Agarwal et al. 2021) defines them.

rliable itself is not a dependency: its 1.2.0 release imports only with ``arch<8`` and
``pandas<3`` (``arch`` 7 fails to import under pandas 3, and rliable refuses ``arch`` 8), so the
few functions the paper's analyses need are written here, to rliable's definitions, and tested
against numbers rliable computed:

* **IQM**, the interquartile mean: the 25% trimmed mean of all scores pooled
  (``scipy.stats.trim_mean(scores, 0.25)``, rliable's ``aggregate_iqm``). With ``n`` scores it
  drops ``floor(n / 4)`` from each end, so it is exactly the mean of the middle 50% when ``n`` is
  a multiple of 4.
* **Top-10% mean** (the paper's "maximal performance"): the mean of the ``ceil(0.1 n)`` best
  scores (at least one, so with fewer than 10 runs it is the best run).
* **Stratified bootstrap** confidence intervals: scores come in strata (rliable's tasks; here the
  (timesteps, dims, tasks) settings); each bootstrap replicate resamples the runs of every stratum
  with replacement, separately, and recomputes the statistic on the pooled replicate; the
  interval is the percentile interval of the replicates (rliable's default ``percentile``).
* **Probability of improvement** ``P(X > Y)``: in each stratum the Mann-Whitney ``U`` statistic of
  X against Y over ``n_x n_y`` (the fraction of pairs where X's run beats Y's, ties counting
  half), averaged over the strata both have runs in.
* **Performance profile** (rliable's run-score distribution): for each threshold ``tau`` the
  fraction of all runs whose score exceeds ``tau``.

Standardisation (:func:`standardise`) is the paper's: z-scores of each metric within each
(timesteps, dims, tasks) combination, so settings of very different difficulty can be pooled.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import scipy.stats

# A vectorised statistic: scores [replicates, n] -> one value per replicate [replicates].
Statistic = Callable[[np.ndarray], np.ndarray]

TOP_FRACTION = 0.1


def iqm(scores: np.ndarray | Sequence[float]) -> float:
    """Interquartile mean of all ``scores`` pooled (25% trimmed from each end)."""
    values = _flat_scores(scores)
    return float(scipy.stats.trim_mean(values, proportiontocut=0.25))


def top_fraction_mean(
    scores: np.ndarray | Sequence[float], fraction: float = TOP_FRACTION
) -> float:
    """Mean of the best ``ceil(fraction * n)`` scores (at least one)."""
    values = np.sort(_flat_scores(scores))
    return float(values[-_top_count(len(values), fraction) :].mean())


def _flat_scores(scores: np.ndarray | Sequence[float]) -> np.ndarray:
    values = np.asarray(scores, dtype=np.float64).ravel()
    if values.size == 0:
        raise ValueError("no scores to aggregate")
    return values


def _top_count(n: int, fraction: float) -> int:
    return max(1, math.ceil(fraction * n - 1e-9))


def iqm_statistic(samples: np.ndarray) -> np.ndarray:
    """:func:`iqm` of each row of ``samples`` ``[replicates, n]``."""
    return scipy.stats.trim_mean(samples, proportiontocut=0.25, axis=1)


def top_fraction_statistic(fraction: float = TOP_FRACTION) -> Statistic:
    """:func:`top_fraction_mean` of each row, as a vectorised statistic."""

    def statistic(samples: np.ndarray) -> np.ndarray:
        k = _top_count(samples.shape[1], fraction)
        return np.sort(samples, axis=1)[:, -k:].mean(axis=1)

    return statistic


def mean_statistic(samples: np.ndarray) -> np.ndarray:
    """The plain mean of each row."""
    return samples.mean(axis=1)


STATISTICS: dict[str, Statistic] = {
    "iqm": iqm_statistic,
    "top10_mean": top_fraction_statistic(TOP_FRACTION),
    "mean": mean_statistic,
}


@dataclass(frozen=True)
class Interval:
    """A point estimate and its bootstrap confidence interval."""

    estimate: float
    low: float
    high: float


def _strata_arrays(strata: Sequence[np.ndarray | Sequence[float]]) -> list[np.ndarray]:
    arrays = [np.asarray(s, dtype=np.float64).ravel() for s in strata]
    arrays = [a for a in arrays if a.size]
    if not arrays:
        raise ValueError("no scores to aggregate")
    return arrays


def _resample(arrays: list[np.ndarray], reps: int, rng: np.random.Generator) -> np.ndarray:
    """``[reps, n]``: every stratum resampled with replacement, then pooled."""
    return np.concatenate([a[rng.integers(0, a.size, size=(reps, a.size))] for a in arrays], axis=1)


def _percentiles(replicates: np.ndarray, confidence: float) -> tuple[float, float]:
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(replicates, [tail, 100.0 - tail])
    return float(low), float(high)


def stratified_bootstrap_ci(
    strata: Sequence[np.ndarray | Sequence[float]],
    statistic: Statistic = iqm_statistic,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> Interval:
    """``statistic`` of the pooled ``strata`` and its stratified-bootstrap percentile interval.

    ``strata`` is one array of run scores per stratum (their sizes may differ). The same
    ``seed`` gives the same interval.
    """
    arrays = _strata_arrays(strata)
    estimate = float(statistic(np.concatenate(arrays)[None, :])[0])
    replicates = statistic(_resample(arrays, reps, np.random.default_rng(seed)))
    return Interval(estimate, *_percentiles(replicates, confidence))


def _pair_win_fraction(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``U / (n_x n_y)`` of rows of ``x [r, n_x]`` against rows of ``y [r, n_y]``: ``[r]``.

    The Mann-Whitney U statistic of X (alternative "greater") counts the pairs with
    ``x > y`` plus half the ties. Computed in chunks of replicates to bound memory.
    """
    out = np.empty(x.shape[0])
    chunk = max(1, 20_000_000 // (x.shape[1] * y.shape[1]))
    for start in range(0, x.shape[0], chunk):
        xs, ys = x[start : start + chunk, :, None], y[start : start + chunk, None, :]
        out[start : start + chunk] = ((xs > ys) + 0.5 * (xs == ys)).mean(axis=(1, 2))
    return out


def _paired_strata(
    x_strata: Sequence[np.ndarray | Sequence[float]],
    y_strata: Sequence[np.ndarray | Sequence[float]],
) -> list[tuple[np.ndarray, np.ndarray]]:
    if len(x_strata) != len(y_strata):
        raise ValueError(f"{len(x_strata)} strata of X but {len(y_strata)} of Y")
    pairs = [
        (np.asarray(x, dtype=np.float64).ravel(), np.asarray(y, dtype=np.float64).ravel())
        for x, y in zip(x_strata, y_strata, strict=True)
    ]
    pairs = [(x, y) for x, y in pairs if x.size and y.size]
    if not pairs:
        raise ValueError("X and Y share no stratum with runs of both")
    return pairs


def probability_of_improvement(
    x_strata: Sequence[np.ndarray | Sequence[float]],
    y_strata: Sequence[np.ndarray | Sequence[float]],
) -> float:
    """``P(X > Y)``: the per-stratum Mann-Whitney ``U / (n_x n_y)`` averaged over the strata
    where both X and Y have runs (strata are matched by position)."""
    pairs = _paired_strata(x_strata, y_strata)
    return float(np.mean([_pair_win_fraction(x[None, :], y[None, :])[0] for x, y in pairs]))


def probability_of_improvement_ci(
    x_strata: Sequence[np.ndarray | Sequence[float]],
    y_strata: Sequence[np.ndarray | Sequence[float]],
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> Interval:
    """:func:`probability_of_improvement` with a percentile interval from a stratified
    bootstrap that resamples X's and Y's runs independently (rliable's
    ``StratifiedIndependentBootstrap``)."""
    pairs = _paired_strata(x_strata, y_strata)
    rng = np.random.default_rng(seed)
    replicates = np.zeros(reps)
    for x, y in pairs:
        xs = x[rng.integers(0, x.size, size=(reps, x.size))]
        ys = y[rng.integers(0, y.size, size=(reps, y.size))]
        replicates += _pair_win_fraction(xs, ys)
    replicates /= len(pairs)
    return Interval(
        probability_of_improvement(x_strata, y_strata), *_percentiles(replicates, confidence)
    )


def performance_profile(
    strata: Sequence[np.ndarray | Sequence[float]],
    taus: np.ndarray | Sequence[float],
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> pd.DataFrame:
    """Fraction of runs scoring above each threshold, with stratified-bootstrap intervals.

    Returns a table with columns ``tau, fraction, low, high`` (one row per ``tau``).
    """
    arrays = _strata_arrays(strata)
    thresholds = np.asarray(taus, dtype=np.float64)
    pooled = np.concatenate(arrays)
    fraction = (pooled[:, None] > thresholds[None, :]).mean(axis=0)
    samples = _resample(arrays, reps, np.random.default_rng(seed))
    replicates = (samples[:, :, None] > thresholds[None, None, :]).mean(axis=1)
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(replicates, [tail, 100.0 - tail], axis=0)
    return pd.DataFrame({"tau": thresholds, "fraction": fraction, "low": low, "high": high})


def standardise(table: pd.DataFrame, columns: Sequence[str], by: Sequence[str]) -> pd.DataFrame:
    """Z-scores of ``columns`` within each group of ``by`` (the paper's standardisation).

    ``(x - mean) / std`` with the population standard deviation (``ddof=0``) of the group's
    finite values; a group whose values are all equal (one run, say) standardises to 0. NaN stays
    NaN. Returns a frame with the same index and one column per entry of ``columns``.
    """
    grouped = table.groupby(list(by), dropna=False, sort=False)
    out = pd.DataFrame(index=table.index)
    for column in columns:
        values = table[column].astype(np.float64)
        mean = grouped[column].transform("mean")
        std = grouped[column].transform(lambda s: s.astype(np.float64).std(ddof=0))
        z = (values - mean) / std.where(std > 0)
        out[column] = z.where(std > 0, 0.0).where(values.notna())
    return out
