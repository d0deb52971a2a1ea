"""gymnasium's CartPole-v1, the platform's first proof task, with two hand-crafted controllers."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from shared.tasks.base import Outcome, RandomController, TaskSpec


class PoleAngleController:
    """Push the cart toward the side the pole is falling to (angle plus damped angular rate).

    A textbook hand-written rule, and a strong one on CartPole-v1: `zenrl match --task cartpole
    --policies pole_angle,random` shows it balancing the full 500 steps. The learner has to match
    it, not beat it; the later robot tasks are where hand-crafted play is beatable.
    """

    def reset(self) -> None:
        pass

    def act(self, obs: Any, rng: np.random.Generator) -> int:
        theta, theta_dot = float(obs[2]), float(obs[3])
        return 1 if theta + 0.5 * theta_dot > 0.0 else 0


def make_cartpole(**kwargs: Any) -> gym.Env:
    return gym.make("CartPole-v1", **kwargs)


def judge_cartpole(
    terminated: bool, truncated: bool, info: Mapping[str, Any], episode_return: float
) -> Outcome:
    # CartPole-v1 truncates at 500 steps: reaching the time limit is balancing the pole.
    return Outcome("balanced", True) if truncated and not terminated else Outcome("fell", False)


CARTPOLE = TaskSpec(
    name="cartpole",
    make_env=make_cartpole,
    controllers={
        "pole_angle": lambda env: PoleAngleController(),
        "random": RandomController,
    },
    judge=judge_cartpole,
    description="gymnasium CartPole-v1 (500-step limit)",
)
