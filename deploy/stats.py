"""Statistics across seeds: the interquartile mean, its stratified-bootstrap interval, and paired tests.

Numbers in, numbers out: nothing here knows of runs, files or transport. The definitions are those of
rliable (Agarwal et al. 2021, *Deep Reinforcement Learning at the Edge of the Statistical Precipice*),
written out with numpy and scipy because the package itself pulls arch, statsmodels, pandas and seaborn:

- **IQM** (interquartile mean): the mean of the scores left once the lowest and highest quarter are cut,
  ``floor(n / 4)`` from each end (``scipy.stats.trim_mean`` with 0.25, as rliable's ``aggregate_iqm``).
  With fewer than 4 scores nothing is cut and the IQM is the mean; with 10 it is the mean of the middle 6.
- **Stratified bootstrap**: scores are an array ``runs × tasks``; one resample draws, for every task
  independently, as many runs as it has with replacement (the runs of one task are never mixed with
  another's); the statistic is computed over the whole resample. ``reps`` resamples give the
  statistic's bootstrap distribution, and the interval is its percentiles (``(1 - confidence) / 2`` and
  ``(1 + confidence) / 2``): rliable's default ``method="percentile"``. With one task this is the plain
  bootstrap over seeds. It only resamples the seeds observed, so with few seeds (below about 5) the
  interval is too narrow.
- **Paired tests** on the same seeds (differences ``a - b`` seed by seed): the Wilcoxon signed-rank test,
  two-sided, pairs with equal values dropped (Wilcoxon's rule), p from scipy's exact distribution, or
  where differences tie or pairs were dropped from its exact permutation over all sign patterns (up to
  13 seeds; its normal approximation beyond); with ``m`` untied pairs the smallest p it can give is
  ``2 / 2**m`` (0.25 for 3 seeds: it cannot reach 0.05 below 6). Beside it the paired
  t-test, which can, but assumes normally distributed differences. Across the pairs of one metric the
  Wilcoxon p-values are Holm-adjusted (Holm 1979), which keeps the chance of any false finding among
  them at or below alpha.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

REPS = 50_000
"""Bootstrap resamples for an interval (rliable's default)."""

CONFIDENCE = 0.95
ALPHA = 0.05
"""Significance level of the paired comparisons (on the Holm-adjusted Wilcoxon p)."""


def iqm(scores: ArrayLike, axis: int | None = None) -> Any:
    """Interquartile mean over all of ``scores`` (``axis=None``, a number) or along ``axis`` (an array)."""
    return stats.trim_mean(np.asarray(scores, dtype=np.float64), 0.25, axis=axis)


Statistic = Callable[..., Any]
"""A statistic of scores that takes ``axis`` as :func:`iqm` does."""


def _as_runs_by_tasks(scores: ArrayLike) -> np.ndarray:
    array = np.asarray(scores, dtype=np.float64)
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2 or array.shape[0] == 0 or array.shape[1] == 0:
        raise ValueError(f"scores must be runs × tasks with at least one of each, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError("scores must be finite")
    return array


def stratified_resamples(scores: ArrayLike, reps: int, rng: np.random.Generator) -> np.ndarray:
    """``reps`` stratified resamples of ``scores`` (runs × tasks, or one task as a 1-D array), each
    flattened: shape ``(reps, runs * tasks)``. Task ``t``'s column of a resample holds only task ``t``'s runs."""
    array = _as_runs_by_tasks(scores)
    runs, tasks = array.shape
    rows = rng.integers(0, runs, size=(reps, runs, tasks))
    return array[rows, np.arange(tasks)].reshape(reps, runs * tasks)


def bootstrap_ci(scores: ArrayLike, statistic: Statistic = iqm, reps: int = REPS, confidence: float = CONFIDENCE,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile interval of ``statistic`` (called with ``axis=1`` on the resamples) over ``reps``
    stratified resamples, drawn from a generator seeded with ``seed`` (the same scores give the same
    interval)."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    values = statistic(stratified_resamples(scores, reps, np.random.default_rng(seed)), axis=1)
    lo, hi = np.percentile(values, [50 * (1 - confidence), 50 * (1 + confidence)])
    return float(lo), float(hi)


def bootstrap_band(values: ArrayLike, reps: int = REPS, confidence: float = CONFIDENCE, seed: int = 0,
                   statistic: Statistic = iqm) -> tuple[np.ndarray, np.ndarray]:
    """:func:`bootstrap_ci` of each column of ``values`` (runs × points, one task), all columns from the
    same resampled runs: column ``j``'s interval is exactly ``bootstrap_ci(values[:, j])``'s."""
    array = _as_runs_by_tasks(values)
    rows = np.random.default_rng(seed).integers(0, array.shape[0], size=(reps, array.shape[0]))
    lo, hi = np.percentile(statistic(array[rows], axis=1), [50 * (1 - confidence), 50 * (1 + confidence)], axis=0)
    return lo, hi


def smallest_wilcoxon_p(untied: int) -> float:
    """The smallest two-sided p of the exact Wilcoxon signed-rank test on ``untied`` nonzero differences."""
    return min(1.0, 2.0 / 2.0**untied) if untied else 1.0


@dataclasses.dataclass(frozen=True)
class Paired:
    """Two methods on the same seeds, ``a - b`` seed by seed."""

    n: int
    """Seeds both methods have."""
    a_better: int
    """Seeds on which ``a`` did better (by the metric's direction)."""
    ties: int
    b_better: int
    median_difference: float
    """Median over the seeds of ``a - b``."""
    wilcoxon_p: float | None
    """Wilcoxon signed-rank, two-sided; None when every pair is tied (nothing to test)."""
    ttest_p: float | None
    """Paired t-test, two-sided; None with fewer than 2 seeds or the same difference on every seed."""
    smallest_p: float
    """The smallest p the exact Wilcoxon test can give on this many untied pairs."""


def paired_test(a: ArrayLike, b: ArrayLike, higher_is_better: bool) -> Paired:
    """Compare ``a`` and ``b``, two equally long sequences of one metric, element ``i`` of both from seed ``i``."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1 or x.size == 0:
        raise ValueError(f"paired scores must be two equally long non-empty sequences, got {x.shape} and {y.shape}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("paired scores must be finite")
    diff = x - y
    sign = diff if higher_is_better else -diff
    untied = int(np.count_nonzero(diff))
    wilcoxon_p = float(stats.wilcoxon(x, y, zero_method="wilcox").pvalue) if untied else None
    ttest_p = None
    if diff.size >= 2 and np.ptp(diff) > 0:
        ttest_p = float(stats.ttest_rel(x, y).pvalue)
    return Paired(n=int(diff.size), a_better=int((sign > 0).sum()), ties=int(diff.size - untied),
                  b_better=int((sign < 0).sum()), median_difference=float(np.median(diff)),
                  wilcoxon_p=wilcoxon_p, ttest_p=ttest_p, smallest_p=smallest_wilcoxon_p(untied))


def holm(pvalues: list[float | None]) -> list[float | None]:
    """Holm's step-down adjustment of a family of p-values (None, nothing tested, stays None and does
    not count): the ``k``-th smallest of ``m`` becomes ``max_{j <= k} min(1, (m - j + 1) p_(j))``."""
    tested = sorted((p, i) for i, p in enumerate(pvalues) if p is not None)
    adjusted: list[float | None] = [None] * len(pvalues)
    running = 0.0
    for rank, (p, i) in enumerate(tested):
        running = max(running, min(1.0, (len(tested) - rank) * p))
        adjusted[i] = running
    return adjusted


def significant(adjusted_p: float | None, alpha: float = ALPHA) -> bool:
    return adjusted_p is not None and adjusted_p < alpha
