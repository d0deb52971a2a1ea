"""The active-sensing task: ``zenrl/ActiveSensing-v0`` (and its harder stand-in for the real
robots, ``zenrl/ActiveSensingHard-v0``), the eq. 6 features and the hand-tuned strategies.

Kwok and Fox, "Reinforcement Learning for Sensing Strategies" (IROS 2004): a legged robot walks
to the ball and kicks it at the goal under a fixed motion controller; what is learned (by LSPI)
is where it points its camera every 0.5 s. Controllers and policies see the observation only.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from shared.tasks.active_sensing.env import (
    ENV_ID,
    HARD_ENV_ID,
    MAX_EPISODE_STEPS,
    OBS_DIM,
    OBS_NAMES,
    ActiveSensingEnv,
)
from shared.tasks.active_sensing.features import EQ6, EQ6_OPPONENT, eq6_features
from shared.tasks.active_sensing.handcrafted import FixedTarget, PanningPolicy, PointingPolicy
from shared.tasks.active_sensing.params import HARD_WORLD, TARGET_NAMES, WorldParams
from shared.tasks.base import Outcome, RandomController, TaskSpec, register_once


def register_env() -> None:
    """Register both env ids once (importing again must not re-register)."""
    register_once(ENV_ID, "shared.tasks.active_sensing.env:ActiveSensingEnv", MAX_EPISODE_STEPS)
    if HARD_ENV_ID not in gym.registry:
        gym.register(
            id=HARD_ENV_ID,
            entry_point="shared.tasks.active_sensing.env:ActiveSensingEnv",
            max_episode_steps=MAX_EPISODE_STEPS,
            kwargs={"hard": True},
        )


register_env()


def make_active_sensing(**kwargs: Any) -> gym.Env:
    """The env; ``hard=True`` (a task argument) gives the harder world."""
    return gym.make(ENV_ID, **kwargs)


def judge_active_sensing(
    terminated: bool, truncated: bool, info: Mapping[str, Any], episode_return: float
) -> Outcome:
    outcome = str(info.get("outcome", "timeout"))
    if truncated and outcome == "running":
        outcome = "timeout"
    return Outcome(outcome, outcome == "goal")


ACTIVE_SENSING = TaskSpec(
    name="active_sensing",
    make_env=make_active_sensing,
    controllers={
        "pointing": lambda env, **params: PointingPolicy(**params),
        "panning": lambda env, **params: PanningPolicy(**params),
        "ball": lambda env, **params: FixedTarget(0),
        "random": RandomController,
    },
    judge=judge_active_sensing,
    description=(
        "active sensing: where a soccer robot looks on its way to kick the ball "
        "(zenrl/ActiveSensing-v0, 120 decisions of 0.5 s)"
    ),
    linear_features={"eq6": EQ6, "eq6_opponent": EQ6_OPPONENT},
)

__all__ = [
    "ACTIVE_SENSING",
    "ENV_ID",
    "EQ6",
    "HARD_ENV_ID",
    "HARD_WORLD",
    "MAX_EPISODE_STEPS",
    "OBS_DIM",
    "OBS_NAMES",
    "TARGET_NAMES",
    "ActiveSensingEnv",
    "PanningPolicy",
    "PointingPolicy",
    "WorldParams",
    "eq6_features",
    "judge_active_sensing",
    "make_active_sensing",
    "register_env",
]
