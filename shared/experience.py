"""Columnar experience buffers that actors fill step by step and ship as one bus message.

Filling preallocated numpy columns and sending one message per batch costs microseconds per
batch; building Python lists per step costs milliseconds (see ZENOH-NOTES: encoding).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from shared.bus.messages import TransitionBatch


class TransitionWriter:
    """Collects transitions into fixed-size columns; ``flush`` turns them into a batch."""

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_shape: tuple[int, ...],
        action_dtype: np.dtype[Any] | type,
        capacity: int,
        extras: dict[str, tuple[tuple[int, ...], Any]] | None = None,
    ) -> None:
        self.capacity = capacity
        self._columns: dict[str, np.ndarray] = {
            "obs": np.zeros((capacity, *obs_shape), np.float32),
            "action": np.zeros((capacity, *action_shape), action_dtype),
            "reward": np.zeros(capacity, np.float32),
            "next_obs": np.zeros((capacity, *obs_shape), np.float32),
            "terminated": np.zeros(capacity, np.bool_),
            "truncated": np.zeros(capacity, np.bool_),
            "episode_id": np.zeros(capacity, np.int64),
            "step_index": np.zeros(capacity, np.int64),
            "policy_version": np.zeros(capacity, np.int64),
        }
        self._extras = {
            name: np.zeros((capacity, *shape), dtype)
            for name, (shape, dtype) in (extras or {}).items()
        }
        self._size = 0

    def __len__(self) -> int:
        return self._size

    @property
    def full(self) -> bool:
        return self._size >= self.capacity

    def add(
        self,
        obs: Any,
        action: Any,
        reward: float,
        next_obs: Any,
        terminated: bool,
        truncated: bool,
        episode_id: int,
        step_index: int,
        policy_version: int,
        **extras: Any,
    ) -> None:
        if self.full:
            raise OverflowError("writer is full: flush before adding")
        i = self._size
        cols = self._columns
        cols["obs"][i] = obs
        cols["action"][i] = action
        cols["reward"][i] = reward
        cols["next_obs"][i] = next_obs
        cols["terminated"][i] = terminated
        cols["truncated"][i] = truncated
        cols["episode_id"][i] = episode_id
        cols["step_index"][i] = step_index
        cols["policy_version"][i] = policy_version
        for name, column in self._extras.items():
            column[i] = extras[name]
        self._size += 1

    def flush(self, job_id: str, actor_id: str, run_id: str, seq: int) -> TransitionBatch:
        """A batch of the rows added since the last flush (copied); the writer starts empty."""
        n = self._size
        self._size = 0
        return TransitionBatch(
            job_id=job_id,
            actor_id=actor_id,
            run_id=run_id,
            seq=seq,
            extras={name: col[:n].copy() for name, col in self._extras.items()},
            **{name: col[:n].copy() for name, col in self._columns.items()},
        )


def select_rows(batch: TransitionBatch, mask: np.ndarray) -> TransitionBatch:
    """The rows of ``batch`` where ``mask`` is True (e.g. those of the current policy version)."""
    arrays = {name: getattr(batch, name)[mask] for name in TransitionBatch.ARRAYS}
    return TransitionBatch(
        job_id=batch.job_id,
        actor_id=batch.actor_id,
        run_id=batch.run_id,
        seq=batch.seq,
        extras={name: column[mask] for name, column in batch.extras.items()},
        **arrays,
    )
