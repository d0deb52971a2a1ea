"""Lessons (Lin 1992): runs of a hand-crafted teacher, recorded as (s, a, r, s') sequences.

A learner with a teacher replays them before it learns and keeps them in its replay memory.
Recording is pure computation - the teacher plays the task's own env under a seeded generator -
so the learner that needs lessons records them itself from the experiment it was given.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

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


def record_lessons(
    task: TaskSpec, task_args: Mapping[str, Any], n_lessons: int, seed: int,
    teacher: str | None = None,
) -> list[Episode]:  # fmt: skip
    """``n_lessons`` runs of the task's teacher (or ``teacher``), each from its own seed."""
    name = teacher or task.teacher
    if name is None or name not in task.controllers:
        raise ValueError(f"task {task.name!r} has no teacher {name!r}; "
                         f"controllers: {sorted(task.controllers)}")  # fmt: skip
    env = task.make_env(**task_args)
    seeds = np.random.SeedSequence([seed, 0x1E550]).generate_state(max(n_lessons, 1))
    lessons = []
    try:
        controller = task.controllers[name](env)
        for i in range(n_lessons):
            rng = np.random.default_rng(int(seeds[i]))
            obs, _ = env.reset(seed=int(seeds[i]))
            controller.reset()
            rows: dict[str, list] = {k: [] for k in ("obs", "action", "reward", "next_obs",
                                                      "terminated", "truncated")}  # fmt: skip
            total = 0.0
            info: dict[str, Any] = {}
            while True:
                action = controller.act(obs, rng)
                next_obs, reward, terminated, truncated, info = env.step(action)
                for key, value in zip(rows, (obs, action, reward, next_obs, terminated,
                                             truncated), strict=True):  # fmt: skip
                    rows[key].append(value)
                total += float(reward)
                obs = next_obs
                if terminated or truncated:
                    break
            outcome = task.outcome(bool(terminated), bool(truncated), info, total)
            lessons.append(
                Episode(
                    obs=np.asarray(rows["obs"], np.float32),
                    action=np.asarray(rows["action"], np.int64),
                    reward=np.asarray(rows["reward"], np.float64),
                    next_obs=np.asarray(rows["next_obs"], np.float32),
                    terminated=np.asarray(rows["terminated"], bool),
                    truncated=np.asarray(rows["truncated"], bool),
                    outcome=outcome.label,
                )
            )
    finally:
        env.close()
    return lessons
