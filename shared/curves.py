"""Learning curves of several runs on one x axis, and the mean across runs with a bootstrap
confidence band: what a sweep's seeds look like overlaid.

Each run's episode returns are smoothed by a running mean, then read as of each point of a grid
that every run covers (the last smoothed value at or before it: no run is extrapolated). The
band resamples the runs, not the episodes: it says how much the mean curve would move with
other seeds, which is the question a sweep asks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


def running_mean(values: npt.ArrayLike, window: int) -> np.ndarray:
    """The mean of each value and up to ``window - 1`` before it."""
    if window < 1:
        raise ValueError(f"window must be at least 1, got {window}")
    y = np.asarray(values, dtype=np.float64)
    sums = np.cumsum(np.concatenate(([0.0], y)))
    starts = np.maximum(np.arange(1, len(y) + 1) - window, 0)
    return (sums[1:] - sums[starts]) / (np.arange(1, len(y) + 1) - starts)


def common_grid(xs: Sequence[npt.ArrayLike], points: int) -> np.ndarray:
    """``points`` evenly spaced x from the latest first x of the runs to the earliest last one:
    where every run has data. Empty when a run has none, or their spans do not meet."""
    if points < 1:
        raise ValueError(f"points must be at least 1, got {points}")
    arrays = [np.asarray(x, dtype=np.float64) for x in xs]
    if not arrays or any(x.size == 0 for x in arrays):
        return np.empty(0)
    lo = max(float(x.min()) for x in arrays)
    hi = min(float(x.max()) for x in arrays)
    if lo > hi:
        return np.empty(0)
    return np.linspace(lo, hi, points if hi > lo else 1)


def as_of(x: npt.ArrayLike, y: npt.ArrayLike, grid: np.ndarray) -> np.ndarray:
    """``y`` at the last ``x`` at or before each grid point (``x`` ascending; the grid starts
    at or after ``x[0]``)."""
    at = np.searchsorted(np.asarray(x, dtype=np.float64), grid, side="right") - 1
    if len(grid) and at.min() < 0:
        raise ValueError("the grid starts before the run's first x")
    return np.asarray(y, dtype=np.float64)[at]


def bootstrap_mean_band(
    runs: np.ndarray, resamples: int, rng: np.random.Generator, level: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """The percentile bootstrap interval of the mean over runs, at each column of ``runs``
    (shape: runs × points): each resample draws as many runs as there are, with replacement."""
    n = runs.shape[0]
    if n == 0:
        raise ValueError("no runs to resample")
    # A resample's mean is its draw counts times the runs, over n: one (resamples × points)
    # product, never the (resamples × runs × points) array of the drawn runs themselves.
    counts = rng.multinomial(n, np.full(n, 1.0 / n), size=resamples)
    means = counts @ runs / n
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(means, [tail, 100.0 - tail], axis=0)
    return low, high


@dataclass(frozen=True)
class Aggregate:
    """Runs on a common grid: each run's smoothed curve, their mean and its confidence band."""

    x: np.ndarray
    runs: np.ndarray  # runs × points
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray


def aggregate(
    curves: Sequence[tuple[npt.ArrayLike, npt.ArrayLike]],
    *,
    window: int,
    points: int,
    resamples: int,
    rng: np.random.Generator,
) -> Aggregate:
    """``curves``: each run's (x, episode return), in any order of x."""
    if not curves:
        raise ValueError("no runs to aggregate")
    ordered = []
    for x, y in curves:
        order = np.argsort(np.asarray(x, dtype=np.float64), kind="stable")
        x_sorted = np.asarray(x, dtype=np.float64)[order]
        ordered.append((x_sorted, running_mean(np.asarray(y, dtype=np.float64)[order], window)))
    grid = common_grid([x for x, _ in ordered], points)
    runs = np.array([as_of(x, smooth, grid) for x, smooth in ordered]).reshape(
        len(curves), len(grid)
    )
    if not len(grid):
        empty = np.empty(0)
        return Aggregate(grid, runs, empty, empty, empty)
    low, high = bootstrap_mean_band(runs, resamples, rng)
    return Aggregate(grid, runs, runs.mean(axis=0), low, high)
