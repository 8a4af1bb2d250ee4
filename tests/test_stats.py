"""deploy.stats on fixed inputs, against values computed by hand: the IQM, the stratified bootstrap's
percentile interval, the paired tests and Holm's adjustment."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from deploy import stats


def test_the_iqm_cuts_a_quarter_of_the_scores_from_each_end_rounded_down():
    assert stats.iqm(range(1, 11)) == 5.5                  # 10 scores: 2 cut each end, mean of 3..8
    assert stats.iqm([1, 2, 3, 4, 5, 6, 7, 1000]) == 4.5   # 8: 2 each end, the outlier gone
    assert stats.iqm([7, 1, 3, 5]) == 4.0                  # 4: 1 each end, mean of 3 and 5
    assert stats.iqm([1, 2, 99]) == 34.0                   # 3: nothing cut, the mean
    assert stats.iqm([[1, 5], [9, 100]]) == 7.0            # all of a matrix, pooled
    assert stats.iqm([[1, 5, 9, 100], [0, 0, 4, 8]], axis=1).tolist() == [7.0, 2.0]


def exact_percentile(outcomes: list[float], q: float) -> float:
    """The value at which the CDF of equally likely ``outcomes`` passes ``q`` (``q`` off its steps)."""
    ordered = sorted(outcomes)
    return ordered[math.floor(q * len(ordered))]


def test_the_interval_is_the_percentiles_of_every_equally_likely_resample():
    scores = [0.0, 3.0, 6.0]
    means = [float(np.mean(draw)) for draw in itertools.product(scores, repeat=3)]   # the 27 resamples
    # CDF steps at 1/27, 4/27, 10/27, ...: the 10 % and 90 % points fall inside steps, at 1 and 5.
    assert (exact_percentile(means, 0.1), exact_percentile(means, 0.9)) == (1.0, 5.0)
    assert stats.bootstrap_ci(scores, statistic=np.mean, confidence=0.8) == (1.0, 5.0)
    assert stats.bootstrap_ci(scores, statistic=np.mean) == (0.0, 6.0)      # 2.5 % < 1/27: the extremes
    assert stats.bootstrap_ci([4.0, 4.0, 4.0]) == (4.0, 4.0)


def test_a_stratified_resample_draws_each_tasks_runs_only_from_that_task():
    scores = np.array([[0.0, 100.0], [3.0, 103.0], [6.0, 106.0]])       # runs × tasks
    resamples = stats.stratified_resamples(scores, 2000, np.random.default_rng(1)).reshape(2000, 3, 2)
    assert set(np.unique(resamples[:, :, 0])) == {0.0, 3.0, 6.0}
    assert set(np.unique(resamples[:, :, 1])) == {100.0, 103.0, 106.0}
    # Each resample's mean is 50 + (M0 + M1) / 2, M0 and M1 independent means of 3 draws from {0, 3, 6}.
    sums = [float(np.mean(a) + np.mean(b)) / 2 + 50 for a in itertools.product([0, 3, 6], repeat=3)
            for b in itertools.product([0, 3, 6], repeat=3)]
    assert stats.bootstrap_ci(scores, statistic=np.mean, confidence=0.8) == (exact_percentile(sums, 0.1),
                                                                            exact_percentile(sums, 0.9))


def test_the_interval_is_the_same_for_the_same_scores_and_refuses_what_it_cannot_resample():
    assert stats.bootstrap_ci([1.0, 5.0, 2.0, 8.0, 3.0]) == stats.bootstrap_ci([1.0, 5.0, 2.0, 8.0, 3.0])
    with pytest.raises(ValueError, match="finite"):
        stats.bootstrap_ci([1.0, math.nan])
    with pytest.raises(ValueError, match="at least one"):
        stats.bootstrap_ci([])
    with pytest.raises(ValueError, match="confidence"):
        stats.bootstrap_ci([1.0], confidence=1.0)


def test_a_band_is_each_columns_interval_from_one_set_of_resamples():
    values = np.array([[0.0, 10.0, 5.0], [3.0, 40.0, 5.0], [6.0, 20.0, 5.0], [9.0, 30.0, 5.0]])   # runs × points
    lo, hi = stats.bootstrap_band(values, reps=3000)
    assert [(a, b) for a, b in zip(lo, hi)] == [stats.bootstrap_ci(values[:, j], reps=3000) for j in range(3)]
    assert (lo[2], hi[2]) == (5.0, 5.0) and lo[1] < hi[1]


def test_wilcoxon_p_is_the_exact_share_of_sign_patterns_at_least_as_extreme():
    # Differences 1, 2, -3, 4, 5, 6: W- = 3. Subsets of ranks 1..6 summing to <= 3: {}, {1}, {2}, {3}, {1, 2}.
    test = stats.paired_test([11, 12, 7, 14, 15, 16], [10] * 6, higher_is_better=True)
    assert test.wilcoxon_p == pytest.approx(2 * 5 / 64)
    assert (test.n, test.a_better, test.ties, test.b_better) == (6, 5, 0, 1)
    assert test.smallest_p == pytest.approx(1 / 32)
    assert test.median_difference == 3.0


def test_three_seeds_all_one_way_give_wilcoxon_0_25_and_the_t_test_its_closed_form():
    test = stats.paired_test([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], higher_is_better=True)
    assert test.wilcoxon_p == pytest.approx(0.25) and test.smallest_p == pytest.approx(0.25)
    t = 2.0 / (1.0 / math.sqrt(3))                 # mean 2, sd 1 of the differences
    assert test.ttest_p == pytest.approx(1 - t / math.sqrt(t * t + 2))   # Student's t, 2 degrees of freedom


def test_lower_is_better_counts_the_smaller_value_as_the_win_and_ties_are_left_out_of_wilcoxon():
    test = stats.paired_test([5000, 7500, 10000, 20000], [10000, 12500, 20000, 20000], higher_is_better=False)
    assert (test.a_better, test.ties, test.b_better) == (3, 1, 0)
    assert test.wilcoxon_p == pytest.approx(0.25)          # the tied seed dropped: 3 left, all one way
    assert test.smallest_p == pytest.approx(0.25)
    assert test.median_difference == -5000.0


def test_nothing_to_test_is_said_so_instead_of_a_p_value():
    same = stats.paired_test([3.0, 4.0, 5.0], [3.0, 4.0, 5.0], higher_is_better=True)
    assert same.wilcoxon_p is None and same.ttest_p is None and same.ties == 3 and same.smallest_p == 1.0
    shifted = stats.paired_test([3.0, 4.0, 5.0], [2.0, 3.0, 4.0], higher_is_better=True)
    assert shifted.ttest_p is None and shifted.wilcoxon_p == pytest.approx(0.25)
    assert stats.paired_test([1.0], [0.0], higher_is_better=True).ttest_p is None
    with pytest.raises(ValueError, match="equally long"):
        stats.paired_test([1.0, 2.0], [1.0], higher_is_better=True)


def test_holm_multiplies_the_kth_smallest_of_m_by_m_minus_k_plus_1_and_keeps_the_order():
    assert stats.holm([0.01, 0.04, None, 0.03]) == pytest.approx([0.03, 0.06, None, 0.06], nan_ok=True)
    assert stats.holm([0.5, 0.01]) == [0.5, 0.02]                  # 0.01 × 2; 0.5 × 1
    assert stats.holm([None]) == [None]
    assert stats.significant(0.049) and not stats.significant(0.05) and not stats.significant(None)
