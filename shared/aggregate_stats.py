"""Aggregate statistics for RL results, as Agarwal et al. (2021, "Deep RL at the edge of the
statistical precipice") recommend; their ``rliable`` package is archived, so the estimators are
written here on numpy and scipy. Pure functions: arrays in, numbers out, every resample drawn
from the ``rng`` the caller passes.

Across training seeds (a score matrix ``[runs, tasks]``, one score per run and task):

- :func:`iqm`, the interquartile mean (the mean of the middle 50% of all scores), and the mean;
- :func:`stratified_bootstrap_ci`: a percentile interval that resamples runs with replacement
  *within each task* (stratified by task), as rliable does;
- :func:`probability_of_improvement`: P(X > Y) of one method's runs over another's, per task
  (the Mann-Whitney U statistic over n*m), averaged over tasks, with its stratified interval.

On the same episodes (paired: episode i of both policies shares its seed):

- :func:`paired_bootstrap_ci`: the interval of a statistic of the per-episode differences
  (returns, lengths), resampling episodes;
- :func:`mcnemar_exact`: McNemar's exact test for two success rates: a two-sided binomial test
  on the discordant episodes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import stats as scipy_stats

Statistic = Callable[[np.ndarray], float]
DEFAULT_RESAMPLES = 2000


@dataclass(frozen=True)
class Interval:
    """A point estimate and its percentile bootstrap interval."""

    estimate: float
    low: float
    high: float
    confidence: float = 0.95

    def excludes_zero(self) -> bool:
        return self.low > 0.0 or self.high < 0.0


def _matrix(scores: np.ndarray) -> np.ndarray:
    """Scores as [runs, tasks] floats: a 1-D array is one task's runs."""
    matrix = np.asarray(scores, dtype=np.float64)
    if matrix.ndim == 1:
        matrix = matrix[:, None]
    if matrix.ndim != 2 or matrix.shape[0] == 0 or matrix.shape[1] == 0:
        raise ValueError(f"scores must be [runs] or [runs, tasks], non-empty; got {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise ValueError("scores must be finite")
    return matrix


def iqm(scores: np.ndarray) -> float:
    """The interquartile mean of all scores: 25% trimmed from each end, then the mean (rliable
    trims ``floor(0.25 n)`` from each end, as ``scipy.stats.trim_mean`` does)."""
    return float(scipy_stats.trim_mean(_matrix(scores).ravel(), proportiontocut=0.25))


def mean(scores: np.ndarray) -> float:
    return float(np.mean(_matrix(scores)))


def _percentiles(samples: np.ndarray, confidence: float) -> tuple[float, float]:
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(samples, [tail, 100.0 - tail])
    return float(low), float(high)


def stratified_bootstrap_ci(
    scores: np.ndarray,
    statistic: Statistic,
    rng: np.random.Generator,
    resamples: int = DEFAULT_RESAMPLES,
    confidence: float = 0.95,
) -> Interval:
    """``statistic`` of the [runs, tasks] scores and its percentile interval: each resample
    draws, for every task on its own, as many runs as it has, with replacement."""
    matrix = _matrix(scores)
    runs, tasks = matrix.shape
    columns = np.arange(tasks)[None, :]
    samples = np.empty(resamples)
    for i in range(resamples):
        rows = rng.integers(0, runs, size=(runs, tasks))
        samples[i] = statistic(matrix[rows, columns])
    low, high = _percentiles(samples, confidence)
    return Interval(statistic(matrix), low, high, confidence)


def _improvement(x: np.ndarray, y: np.ndarray) -> float:
    """Mean over tasks of P(x > y) + 0.5 P(x == y) over every pair of their runs."""
    per_task = []
    for task in range(x.shape[1]):
        a, b = x[:, task][:, None], y[:, task][None, :]
        per_task.append(float(np.mean((a > b) + 0.5 * (a == b))))
    return float(np.mean(per_task))


def probability_of_improvement(
    x: np.ndarray,
    y: np.ndarray,
    rng: np.random.Generator,
    resamples: int = DEFAULT_RESAMPLES,
    confidence: float = 0.95,
) -> Interval:
    """P(X > Y): how likely a run of method X scores above a run of method Y on a task, ties
    counting half, averaged over tasks; with its stratified bootstrap interval (the runs of X
    and of Y resampled on their own, task by task). ``x`` [n, tasks], ``y`` [m, tasks]."""
    xs, ys = _matrix(x), _matrix(y)
    if xs.shape[1] != ys.shape[1]:
        raise ValueError(f"x has {xs.shape[1]} tasks and y {ys.shape[1]}")
    tasks = np.arange(xs.shape[1])[None, :]
    samples = np.empty(resamples)
    for i in range(resamples):
        rx = rng.integers(0, xs.shape[0], size=xs.shape)
        ry = rng.integers(0, ys.shape[0], size=ys.shape)
        samples[i] = _improvement(xs[rx, tasks], ys[ry, tasks])
    low, high = _percentiles(samples, confidence)
    return Interval(_improvement(xs, ys), low, high, confidence)


def paired_bootstrap_ci(
    a: np.ndarray,
    b: np.ndarray,
    rng: np.random.Generator,
    statistic: Statistic = np.mean,  # type: ignore[assignment]
    resamples: int = DEFAULT_RESAMPLES,
    confidence: float = 0.95,
) -> Interval:
    """``statistic`` of ``a - b`` over paired episodes (episode i of both on the same seed) and
    its percentile interval, resampling episodes with replacement. Above zero: a is higher."""
    first, second = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if first.shape != second.shape or first.ndim != 1 or first.size == 0:
        raise ValueError(
            f"paired samples need one equal, non-empty length: {first.shape}, {second.shape}"
        )
    if not (np.all(np.isfinite(first)) and np.all(np.isfinite(second))):
        raise ValueError("paired samples must be finite")
    difference = first - second
    n = difference.size
    samples = np.array(
        [float(statistic(difference[rng.integers(0, n, size=n)])) for _ in range(resamples)]
    )
    low, high = _percentiles(samples, confidence)
    return Interval(float(statistic(difference)), low, high, confidence)


@dataclass(frozen=True)
class McNemar:
    """McNemar's exact test on paired successes: ``only_a`` episodes that a won and b lost,
    ``only_b`` the reverse; ``p_value`` two-sided (H0: either is as likely)."""

    only_a: int
    only_b: int
    p_value: float


def mcnemar_exact(success_a: np.ndarray, success_b: np.ndarray) -> McNemar:
    """The exact (binomial) McNemar test: under H0 each discordant episode is a's with
    probability 1/2, so p = min(1, 2 P(Binomial(b + c, 1/2) <= min(b, c)))."""
    first, second = np.asarray(success_a, dtype=bool), np.asarray(success_b, dtype=bool)
    if first.shape != second.shape or first.ndim != 1:
        raise ValueError(f"paired successes need one equal length: {first.shape}, {second.shape}")
    only_a = int(np.sum(first & ~second))
    only_b = int(np.sum(~first & second))
    discordant = only_a + only_b
    if discordant == 0:
        return McNemar(0, 0, 1.0)
    tail = float(scipy_stats.binom.cdf(min(only_a, only_b), discordant, 0.5))
    return McNemar(only_a, only_b, min(1.0, 2.0 * tail))
