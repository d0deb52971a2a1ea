"""Lessons (Lin 1992): runs of a hand-crafted teacher, recorded as (s, a, r, s') sequences.

A learner with a teacher replays them before it learns and keeps them in its replay memory.
Recording is pure computation - the teacher plays the task's own env under a seeded generator -
so the learner that needs lessons records them itself from the experiment it was given.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.bus.messages import TransitionBatch
from shared.seeds import training_seeds
from shared.tasks.base import TaskSpec


@dataclass(frozen=True)
class Episode:
    """One episode's transitions in time order, columnar."""

    obs: np.ndarray  # float32 [n, *obs_shape]
    action: np.ndarray  # int64 [n]
    reward: np.ndarray  # float64 [n]
    next_obs: np.ndarray  # float32 [n, *obs_shape]
    terminated: np.ndarray  # bool [n]
    truncated: np.ndarray  # bool [n]
    outcome: str = ""

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    def as_batch(self, run_id: str, episode_id: int, policy_version: int = 0) -> TransitionBatch:
        """The episode as the transition batch an actor would have sent for it."""
        n = len(self)
        return TransitionBatch(
            job_id="local",
            actor_id="local",
            run_id=run_id,
            seq=episode_id,
            obs=self.obs,
            action=self.action,
            reward=self.reward.astype(np.float32),
            next_obs=self.next_obs,
            terminated=self.terminated,
            truncated=self.truncated,
            episode_id=np.full(n, episode_id, np.int64),
            step_index=np.arange(n, dtype=np.int64),
            policy_version=np.full(n, policy_version, np.int64),
        )


def play_episode(
    task: TaskSpec, env: Any, act: Callable[[Any, np.random.Generator], Any], seed: int
) -> Episode:
    """One episode from ``env.reset(seed=seed)``; ``act(obs, rng)`` picks each action."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    columns: tuple[list, ...] = ([], [], [], [], [], [])
    total = 0.0
    info: dict[str, Any] = {}
    while True:
        action = act(obs, rng)
        next_obs, reward, terminated, truncated, info = env.step(action)
        for column, value in zip(
            columns, (obs, action, reward, next_obs, terminated, truncated), strict=True
        ):
            column.append(value)
        total += float(reward)
        obs = next_obs
        if terminated or truncated:
            break
    outcome = task.outcome(bool(terminated), bool(truncated), info, total)
    return Episode(
        obs=np.asarray(columns[0], np.float32),
        action=np.asarray(columns[1], np.int64),
        reward=np.asarray(columns[2], np.float64),
        next_obs=np.asarray(columns[3], np.float32),
        terminated=np.asarray(columns[4], bool),
        truncated=np.asarray(columns[5], bool),
        outcome=outcome.label,
    )


def record_lessons(
    task: TaskSpec,
    task_args: Mapping[str, Any],
    n_lessons: int,
    seed: int,
    teacher: str | None = None,
) -> list[Episode]:
    """``n_lessons`` runs of the task's teacher (or ``teacher``), each from its own seed."""
    name = teacher or task.teacher
    if name is None or name not in task.controllers:
        raise ValueError(
            f"task {task.name!r} has no teacher {name!r}; controllers: {sorted(task.controllers)}"
        )
    env = task.make_env(**task_args)
    seeds = training_seeds(np.random.SeedSequence([seed, 0x1E550]), max(n_lessons, 1))
    try:
        controller = task.controllers[name](env)
        lessons = []
        for i in range(n_lessons):
            controller.reset()
            lessons.append(play_episode(task, env, controller.act, seeds[i]))
        return lessons
    finally:
        env.close()
