"""The replay memory of :mod:`shared.algorithms.neural_q`: a uniform ring of transitions beside
a pool of the teacher's lessons that is never evicted."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

COLUMNS = ("obs", "action", "reward", "next_obs", "terminated")


@dataclasses.dataclass(frozen=True)
class Transitions:
    """Transitions as the net sees them: the observation slice (unscaled), unscaled rewards."""

    obs: np.ndarray  # float32 [n, d]
    action: np.ndarray  # int64 [n]
    reward: np.ndarray  # float32 [n]
    next_obs: np.ndarray  # float32 [n, d]
    terminated: np.ndarray  # bool [n]

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    @classmethod
    def empty(cls, n: int, obs_dim: int) -> Transitions:
        return cls(
            np.zeros((n, obs_dim), np.float32),
            np.zeros(n, np.int64),
            np.zeros(n, np.float32),
            np.zeros((n, obs_dim), np.float32),
            np.zeros(n, bool),
        )

    def take(self, idx: np.ndarray) -> Transitions:
        return Transitions(*(getattr(self, k)[idx] for k in COLUMNS))

    @staticmethod
    def concat(parts: Sequence[Transitions]) -> Transitions:
        return Transitions(*(np.concatenate([getattr(p, k) for p in parts]) for k in COLUMNS))


class ReplayBuffer:
    """A ring of ``capacity`` transitions, the oldest overwritten first; sampled uniformly."""

    def __init__(self, capacity: int, obs_dim: int) -> None:
        self.capacity = capacity
        self.data = Transitions.empty(capacity, obs_dim)
        self.size = self.pos = 0

    def __len__(self) -> int:
        return self.size

    def add(self, rows: Transitions) -> None:
        n = len(rows)
        if n > self.capacity:  # only the newest rows would survive anyway
            rows, n = rows.take(np.arange(n - self.capacity, n)), self.capacity
        idx = (self.pos + np.arange(n)) % self.capacity
        for k in COLUMNS:
            getattr(self.data, k)[idx] = getattr(rows, k)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)


def sample_indices(
    rng: np.random.Generator,
    n_own: int,
    n_lessons: int,
    batch_size: int,
    lesson_fraction: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Row numbers ``(own, lessons)`` for one minibatch (see the module docstring)."""
    if lesson_fraction is None or n_own == 0 or n_lessons == 0:
        idx = rng.integers(n_own + n_lessons, size=batch_size)
        return idx[idx < n_own], idx[idx >= n_own] - n_own
    n_from_lessons = int(round(lesson_fraction * batch_size))
    return (
        rng.integers(n_own, size=batch_size - n_from_lessons),
        rng.integers(n_lessons, size=n_from_lessons),
    )
