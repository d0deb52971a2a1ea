"""The mountain-car task: gymnasium's MountainCar-v0 (``zenrl/MountainCar-v0``, which adds a
``starts`` task argument), RBF features for LSPI and the energy-pumping controller.

A small, classic benchmark for least-squares policy iteration on radial-basis features
(Lagoudakis & Parr 2003's method; their own benchmarks were the pendulum and the bicycle). An
episode succeeds when the car reaches the hill top (terminated) within 200 steps; reward is -1
per step. Controllers and policies see the observation (position, velocity) only.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from shared.tasks.base import Outcome, RandomController, TaskSpec, register_once
from shared.tasks.mountain_car.env import ENV_ID, MAX_EPISODE_STEPS, OBS_NAMES, MountainCarStartsEnv
from shared.tasks.mountain_car.features import rbf_feature_set, rbf_features
from shared.tasks.mountain_car.handcrafted import EnergyPumping


def register_env() -> None:
    """Register ``zenrl/MountainCar-v0`` once (importing again must not re-register)."""
    register_once(ENV_ID, "shared.tasks.mountain_car.env:MountainCarStartsEnv", MAX_EPISODE_STEPS)


register_env()


def make_mountain_car(**kwargs: Any) -> gym.Env:
    """The env; ``starts="uniform"`` (a task argument) spreads the start states."""
    return gym.make(ENV_ID, **kwargs)


def judge_mountain_car(
    terminated: bool, truncated: bool, info: Mapping[str, Any], episode_return: float
) -> Outcome:
    # The env terminates only at the goal; the time limit truncates.
    return Outcome("goal", True) if terminated else Outcome("timeout", False)


# 5 x 5 centres, width 0.2 of the scaled range (a little under the 0.25 spacing): 26 weights per
# action. Chosen on training seeds only (in-process LSPI, 400 episodes, epsilon 0.1, greedy
# play from the standard starts on episode seeds 5,000+): width 0.2 reached the goal in 99.75%
# over seeds 0-7 (none below 98%); width 0.25 fell to 43% on one of seeds 1-7, and a 7 x 7 grid
# of width 0.15 to 72% on one of seeds 0-7.
RBF5 = rbf_feature_set(grid=5, sigma=0.2)

MOUNTAIN_CAR = TaskSpec(
    name="mountain_car",
    make_env=make_mountain_car,
    controllers={
        "energy_pumping": lambda env: EnergyPumping(),
        "random": RandomController,
    },
    judge=judge_mountain_car,
    description="gymnasium MountainCar-v0 (200-step limit), as zenrl/MountainCar-v0",
    linear_features={"rbf5": RBF5},
)

__all__ = [
    "ENV_ID",
    "MAX_EPISODE_STEPS",
    "MOUNTAIN_CAR",
    "OBS_NAMES",
    "RBF5",
    "EnergyPumping",
    "MountainCarStartsEnv",
    "judge_mountain_car",
    "make_mountain_car",
    "rbf_feature_set",
    "rbf_features",
]
