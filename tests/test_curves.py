"""Curves of several runs on one grid (shared/curves.py): the running mean, the common grid, the
as-of reading and the bootstrap band, each against a case worked by hand."""

from __future__ import annotations

import numpy as np
import pytest

from shared.curves import aggregate, as_of, bootstrap_mean_band, common_grid, running_mean


def test_running_mean_averages_up_to_window_values() -> None:
    assert running_mean([1.0, 3.0, 5.0, 7.0], window=2).tolist() == [1.0, 2.0, 4.0, 6.0]
    assert running_mean([1.0, 3.0, 5.0], window=10).tolist() == [1.0, 2.0, 3.0]
    assert running_mean([], window=3).tolist() == []
    with pytest.raises(ValueError, match="window"):
        running_mean([1.0], window=0)


def test_the_grid_spans_only_what_every_run_covers() -> None:
    assert common_grid([[0, 10, 20], [5, 15, 30]], points=4).tolist() == [5, 10, 15, 20]
    assert common_grid([[0, 10], [10, 30]], points=4).tolist() == [10]  # they meet at one x
    assert common_grid([[0, 10], [20, 30]], points=4).size == 0  # they do not meet
    assert common_grid([[0, 10], []], points=4).size == 0  # a run without episodes yet


def test_as_of_reads_the_last_value_at_or_before_each_x() -> None:
    grid = np.array([10.0, 14.0, 20.0, 31.0])
    assert as_of([10, 20, 30], [1.0, 2.0, 3.0], grid).tolist() == [1.0, 1.0, 2.0, 3.0]
    with pytest.raises(ValueError, match="before"):
        as_of([10, 20], [1.0, 2.0], np.array([5.0]))


def test_the_band_of_two_runs_is_the_two_runs() -> None:
    """Resampling 2 runs gives the mean of (a, a), (a, b) or (b, b), with chances 1/4, 1/2, 1/4:
    the 2.5th percentile is a and the 97.5th is b (all 1000 draws missing a: (3/4)**1000)."""
    runs = np.array([[1.0, 10.0], [3.0, 30.0]])
    low, high = bootstrap_mean_band(runs, 1000, np.random.default_rng(0))
    assert low.tolist() == [1.0, 10.0] and high.tolist() == [3.0, 30.0]


def test_the_band_of_identical_runs_is_their_curve_and_it_narrows_with_more_runs() -> None:
    same = np.tile([[5.0, 6.0]], (4, 1))
    low, high = bootstrap_mean_band(same, 200, np.random.default_rng(1))
    assert low.tolist() == high.tolist() == [5.0, 6.0]
    rng = np.random.default_rng(2)
    spread = [np.ptp(bootstrap_mean_band(rng.normal(size=(n, 1)), 2000, rng)) for n in (5, 500)]
    # The standard error of a mean of n goes as 1 / sqrt(n): 10x narrower for 100x the runs.
    assert spread[1] < spread[0] / 4


def test_aggregate_smooths_aligns_and_averages_runs() -> None:
    curves = [
        ([10, 20, 30, 40], [0.0, 2.0, 4.0, 6.0]),
        ([40, 15, 25], [8.0, 2.0, 4.0]),  # in any order of x
    ]
    result = aggregate(curves, window=2, points=3, resamples=500, rng=np.random.default_rng(0))
    assert result.x.tolist() == [15.0, 27.5, 40.0]
    # run 0 smoothed: 0, 1, 3, 5 at 10..40; run 1 sorted (15, 25, 40): 2, 3, 6
    assert result.runs.tolist() == [[0.0, 1.0, 5.0], [2.0, 3.0, 6.0]]
    assert result.mean.tolist() == [1.0, 2.0, 5.5]
    assert result.low.tolist() == [0.0, 1.0, 5.0] and result.high.tolist() == [2.0, 3.0, 6.0]


def test_aggregate_of_runs_that_do_not_meet_is_empty() -> None:
    result = aggregate(
        [([1, 2], [1.0, 1.0]), ([5, 6], [1.0, 1.0])],
        window=1,
        points=10,
        resamples=10,
        rng=np.random.default_rng(0),
    )
    assert result.x.size == result.mean.size == result.low.size == 0
    assert result.runs.shape == (2, 0)
    with pytest.raises(ValueError, match="no runs"):
        aggregate([], window=1, points=10, resamples=10, rng=np.random.default_rng(0))
