"""shared/aggregate_stats.py against worked examples, done by hand below each test's data."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as scipy_stats

from shared import aggregate_stats as st


def rng() -> np.random.Generator:
    return np.random.default_rng(2021)


def test_iqm_is_the_mean_of_the_middle_half() -> None:
    # 0..9: floor(0.25 * 10) = 2 trimmed from each end, leaving 2..7, whose mean is 4.5.
    assert st.iqm(np.arange(10.0)) == pytest.approx(4.5)
    # [runs, tasks] is pooled: 8 scores, 2 trimmed each end: mean(3, 4, 5, 6) = 4.5.
    assert st.iqm(np.array([[1.0, 8.0], [2.0, 7.0], [3.0, 6.0], [4.0, 5.0]])) == 4.5
    # An outlier moves the mean, not the IQM.
    assert st.iqm([1.0, 2.0, 3.0, 4.0, 1000.0, 2.5, 3.5, 1.5]) == pytest.approx(2.75)
    with pytest.raises(ValueError, match="finite"):
        st.iqm([1.0, float("nan")])


def test_the_stratified_bootstrap_resamples_runs_within_each_task() -> None:
    # Task 0 scores 0 or 1, task 1 scores 100 or 101: a resample that mixed tasks would put
    # task 1's mean below 100.
    scores = np.array([[0.0, 100.0], [1.0, 101.0], [0.0, 101.0]])
    seen = []

    def task1_mean(matrix: np.ndarray) -> float:
        assert matrix.shape == (3, 2)  # every task keeps its number of runs
        seen.append(set(matrix[:, 1]) <= {100.0, 101.0} and set(matrix[:, 0]) <= {0.0, 1.0})
        return float(matrix[:, 1].mean())

    interval = st.stratified_bootstrap_ci(scores, task1_mean, rng(), resamples=500)
    assert all(seen) and len(seen) == 501  # 500 resamples and the estimate itself
    assert interval.estimate == pytest.approx(302 / 3)
    assert 100.0 <= interval.low <= interval.estimate <= interval.high <= 101.0
    flat = st.stratified_bootstrap_ci(np.full((5, 3), 7.0), st.iqm, rng(), resamples=200)
    assert (flat.low, flat.estimate, flat.high) == (7.0, 7.0, 7.0)


def test_the_bootstrap_interval_of_a_mean_agrees_with_the_t_interval() -> None:
    # 400 draws of N(10, 2): the t interval is 10 +- 1.966 * 2 / 20 ~ +-0.197; the percentile
    # bootstrap of the mean must give about the same width (within 15%).
    data = np.random.default_rng(7).normal(10.0, 2.0, size=400)
    interval = st.stratified_bootstrap_ci(data, st.mean, rng(), resamples=4000)
    half = scipy_stats.t.ppf(0.975, 399) * data.std(ddof=1) / np.sqrt(400)
    assert (interval.high - interval.low) / 2 == pytest.approx(half, rel=0.15)
    assert interval.low < data.mean() < interval.high


def test_probability_of_improvement_counts_pairs_and_half_ties() -> None:
    # x = [1, 2, 3] against y = [2, 2]: the pairs (1,2) (1,2) lose, (2,2) (2,2) tie (0.5 each),
    # (3,2) (3,2) win: (0 + 0 + 0.5 + 0.5 + 1 + 1) / 6 = 0.5.
    assert st.probability_of_improvement([1.0, 2.0, 3.0], [2.0, 2.0], rng()).estimate == 0.5
    better = st.probability_of_improvement([5.0, 6.0, 7.0], [1.0, 2.0], rng(), resamples=200)
    assert (better.low, better.estimate, better.high) == (1.0, 1.0, 1.0)
    # Two tasks: P = 1 on the first, 0 on the second; averaged over tasks: 0.5.
    two = st.probability_of_improvement([[9.0, 0.0], [8.0, 1.0]], [[1.0, 5.0], [2.0, 6.0]], rng())
    assert two.estimate == 0.5
    with pytest.raises(ValueError, match="tasks"):
        st.probability_of_improvement(np.ones((2, 2)), np.ones((2, 3)), rng())


def test_the_paired_bootstrap_works_on_per_episode_differences() -> None:
    a = np.array([10.0, 12.0, 9.0, 11.0])
    assert st.paired_bootstrap_ci(a, a - 2.0, rng(), resamples=300) == st.Interval(2.0, 2.0, 2.0)
    # Differences +1, -1, +3, +1: mean 1; every resample's mean lies in [-1, 3].
    b = a - np.array([1.0, -1.0, 3.0, 1.0])
    interval = st.paired_bootstrap_ci(a, b, rng(), resamples=2000)
    assert interval.estimate == 1.0 and -1.0 <= interval.low < 1.0 < interval.high <= 3.0
    # Pairing matters: each episode's own difficulty (sd 50) cancels in the differences, so a
    # gain of 0.5 with noise sd 1 is found (se ~0.03), which 50 / sqrt(1000) ~ 1.6 would hide.
    noise = np.random.default_rng(3)
    episodes = noise.normal(0.0, 50.0, size=1000)
    gain = st.paired_bootstrap_ci(episodes + 0.5 + noise.normal(0, 1, 1000), episodes, rng())
    assert gain.excludes_zero() and 0.4 < gain.low < 0.5 < gain.high < 0.6
    with pytest.raises(ValueError, match="equal"):
        st.paired_bootstrap_ci([1.0, 2.0], [1.0], rng())


def test_mcnemar_exact_on_the_discordant_episodes() -> None:
    # a wins 1 episode b loses, b wins 9 that a loses (concordant ones do not count):
    # p = 2 * P(Binomial(10, 1/2) <= 1) = 2 * (1 + 10) / 1024 = 22 / 1024.
    a = np.array([1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 0], dtype=bool)
    b = np.array([0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0], dtype=bool)
    test = st.mcnemar_exact(a, b)
    assert (test.only_a, test.only_b) == (1, 9)
    assert test.p_value == pytest.approx(22 / 1024)
    # Balanced discordance: nothing to tell, p = 1 (capped); none at all: p = 1.
    assert st.mcnemar_exact([1, 0, 1, 0], [0, 1, 0, 1]).p_value == 1.0
    assert st.mcnemar_exact([1, 1], [1, 1]) == st.McNemar(0, 0, 1.0)
