"""The emitter localization task: ``zenrl/Emitter-v0`` and its model-based baselines.

The controllers are model-based planners: they read the estimator's state through the env's
documented read-only accessor ``env.unwrapped.planner_view()`` (platform pose, estimate, Fisher
information, covariance, bearing batch, sensor and movement model), which the controller factory
gets because a :data:`~shared.tasks.base.ControllerFactory` receives the env. The true emitter
position is never part of that view. Learned policies see only the observation.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from shared.tasks.base import Outcome, RandomController, TaskSpec, register_once
from shared.tasks.emitter.env import ENV_ID, MAX_EPISODE_STEPS, EmitterEnv
from shared.tasks.emitter.planners import MyopicController, RolloutController


def register_env() -> None:
    """Register ``zenrl/Emitter-v0`` once (importing the package again must not re-register)."""
    register_once(ENV_ID, "shared.tasks.emitter.env:EmitterEnv", MAX_EPISODE_STEPS)


register_env()


def make_emitter(**kwargs: Any) -> gym.Env:
    return gym.make(ENV_ID, **kwargs)


def judge_emitter(
    terminated: bool, truncated: bool, info: Mapping[str, Any], episode_return: float
) -> Outcome:
    return Outcome("localized", True) if terminated else Outcome("timeout", False)


EMITTER = TaskSpec(
    name="emitter",
    make_env=make_emitter,
    controllers={
        "myopic": MyopicController,
        "rollout": RolloutController,
        "random": RandomController,
    },
    judge=judge_emitter,
    description="bearing-only emitter localization (zenrl/Emitter-v0, 500-step limit)",
)

__all__ = ["EMITTER", "ENV_ID", "EmitterEnv", "judge_emitter", "make_emitter", "register_env"]
