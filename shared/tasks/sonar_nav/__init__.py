"""The sonar navigation task: ``zenrl/SonarNav-v0`` and the paper's RuleNavigation program.

"Q-Learning with a teacher" (Sections 3-5): a MagellanPro-like robot reaches a goal 1.41 m away
by sonar and odometry alone. The observation carries the paper's nine-valued state, whose
Q-table row is :func:`state_index` (``N_STATES`` = 4^7 * 9^2); RuleNavigation is the teacher
whose runs the paper replays as lessons. Controllers see the observation only.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from shared.tasks.base import DiscreteState, Outcome, RandomController, TaskSpec, register_once
from shared.tasks.sonar_nav.discretize import (
    N_SONAR_BINS,
    N_STATES,
    goal_bins,
    overlap_views,
    sonar_bins,
    state_index,
)
from shared.tasks.sonar_nav.env import (
    ACTIONS,
    ENV_ID,
    GOAL_SLICE,
    MAX_EPISODE_STEPS,
    SONAR_SLICE,
    STATE_SLICE,
    SonarNavEnv,
)
from shared.tasks.sonar_nav.rule_navigation import RuleNavigationController


def register_env() -> None:
    """Register ``zenrl/SonarNav-v0`` once (importing the package again must not re-register)."""
    register_once(ENV_ID, "shared.tasks.sonar_nav.env:SonarNavEnv", MAX_EPISODE_STEPS)


register_env()


def make_sonar_nav(**kwargs: Any) -> gym.Env:
    return gym.make(ENV_ID, **kwargs)


def judge_sonar_nav(
    terminated: bool, truncated: bool, info: Mapping[str, Any], episode_return: float
) -> Outcome:
    # Success is the robot's own belief (odometric goal distance), as on the real robot.
    outcome = info.get("outcome")
    if outcome == "goal":
        return Outcome("goal", True)
    if outcome == "bump":
        return Outcome("bump", False)
    return Outcome("timeout", False)


SONAR_NAV = TaskSpec(
    name="sonar_nav",
    make_env=make_sonar_nav,
    controllers={
        "rule_navigation": lambda env: RuleNavigationController(),
        "random": RandomController,
    },
    judge=judge_sonar_nav,
    description="sonar navigation to a goal 1.41 m away (zenrl/SonarNav-v0, 100-move limit)",
    discrete_state=DiscreteState(N_STATES, state_index),
    teacher="rule_navigation",
)

__all__ = [
    "ACTIONS",
    "ENV_ID",
    "GOAL_SLICE",
    "MAX_EPISODE_STEPS",
    "N_SONAR_BINS",
    "N_STATES",
    "SONAR_NAV",
    "SONAR_SLICE",
    "STATE_SLICE",
    "RuleNavigationController",
    "SonarNavEnv",
    "goal_bins",
    "judge_sonar_nav",
    "make_sonar_nav",
    "overlap_views",
    "register_env",
    "sonar_bins",
    "state_index",
]
