"""Policy lag: how many versions behind the learner's the weights that played a row were.

An asynchronous learner's host (:class:`services.learner.job.JobLearner`, for a learner whose
:class:`~shared.algorithms.base.LearnerSpec` sets ``max_policy_lag``) splits each batch into the
rows within the limit, which it feeds, and the older ones, which it drops and counts. Every
row's lag goes into a histogram over power-of-two buckets, which the learner's status carries as
metrics (``lag/...``) and the dashboard draws.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Upper ends of the buckets: 0, 1, 2, 3-4, 5-8, 9-16, 17-32, 33-64, then everything above.
BUCKET_TOPS = (0, 1, 2, 4, 8, 16, 32, 64)


def bucket_labels() -> list[str]:
    labels, low = [], 0
    for top in BUCKET_TOPS:
        labels.append(str(top) if top == low else f"{low}-{top}")
        low = top + 1
    return [*labels, f"{low}+"]


@dataclass
class LagHistogram:
    """Counts of row lags since the job started (a restarted learner starts afresh)."""

    counts: np.ndarray = field(default_factory=lambda: np.zeros(len(BUCKET_TOPS) + 1, np.int64))
    dropped: int = 0
    total: int = 0
    lag_sum: int = 0
    max_lag: int = 0

    def add(self, lags: np.ndarray, dropped: int) -> None:
        lags = np.asarray(lags, dtype=np.int64)
        if lags.size == 0:
            return
        buckets = np.searchsorted(np.asarray(BUCKET_TOPS), lags, side="left")
        self.counts += np.bincount(buckets, minlength=len(self.counts))
        self.total += int(lags.size)
        self.lag_sum += int(lags.sum())
        self.max_lag = max(self.max_lag, int(lags.max()))
        self.dropped += dropped

    def metrics(self) -> dict[str, float]:
        """The histogram as shares of every row seen, plus mean, max and the dropped share."""
        if self.total == 0:
            return {}
        out = {
            f"lag/share/{label}": float(count) / self.total
            for label, count in zip(bucket_labels(), self.counts, strict=True)
        }
        out["lag/mean"] = self.lag_sum / self.total
        out["lag/max"] = float(self.max_lag)
        out["lag/dropped_share"] = self.dropped / self.total
        return out


def split_by_lag(
    policy_version: np.ndarray, current_version: int, max_lag: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(lags, keep, future)``: each row's lag behind ``current_version``, which rows are
    within ``max_lag``, and which claim a later version than the learner's (lag 0, not kept:
    no such weights were published)."""
    versions = np.asarray(policy_version, dtype=np.int64)
    raw = current_version - versions
    future = raw < 0
    keep = ~future & (raw <= max_lag)
    return np.maximum(raw, 0), keep, future
