"""The Khepera foraging task: ``zenrl/KheperaForaging-v0`` and its handcrafted switching.

"Modular Reinforcement Learning: A Case Study in a Robot Domain" (Section 3): find a ball, bring
it to the stick in a corner and hit the stick with it, by switching between five modules whose
clock ticks when one of seven binary features changes. The observation is those features; a
tabular learner's state is their integer code (:func:`state_indices`, ``N_STATES`` = 128).
Controllers see the observation only.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from shared.tasks.base import DiscreteState, Outcome, TaskSpec, register_once
from shared.tasks.khepera.env import ENV_ID, JAM_REWARD, MAX_EPISODE_STEPS, KheperaForagingEnv
from shared.tasks.khepera.features import (
    FEATURE_NAMES,
    N_FEATURES,
    N_STATES,
    FeatureParams,
    features_of,
    state_index,
    state_indices,
)
from shared.tasks.khepera.handcrafted import HandcraftedSwitch, RandomAdmissible, admissible_modules
from shared.tasks.khepera.modules import MODULE_NAMES, N_MODULES, ModuleParams, admissible


def register_env() -> None:
    """Register ``zenrl/KheperaForaging-v0`` once (importing again must not re-register)."""
    register_once(ENV_ID, "shared.tasks.khepera.env:KheperaForagingEnv", MAX_EPISODE_STEPS)


register_env()


def make_khepera(**kwargs: Any) -> gym.Env:
    return gym.make(ENV_ID, **kwargs)


def judge_khepera(
    terminated: bool, truncated: bool, info: Mapping[str, Any], episode_return: float
) -> Outcome:
    outcome = info.get("outcome")
    if outcome == "goal":
        return Outcome("goal", True)
    if outcome == "jammed":
        return Outcome("jammed", False)
    return Outcome("timeout", False)


KHEPERA = TaskSpec(
    name="khepera",
    make_env=make_khepera,
    controllers={
        "handcrafted": lambda env: HandcraftedSwitch(),
        "random": lambda env: RandomAdmissible(),
    },
    judge=judge_khepera,
    description=(
        "Khepera foraging: switch 5 modules to bring a ball to the stick "
        "(zenrl/KheperaForaging-v0, 150-decision limit)"
    ),
    discrete_state=DiscreteState(N_STATES, state_indices),
    action_mask=admissible_modules,
)

__all__ = [
    "ENV_ID",
    "FEATURE_NAMES",
    "JAM_REWARD",
    "KHEPERA",
    "MAX_EPISODE_STEPS",
    "MODULE_NAMES",
    "N_FEATURES",
    "N_MODULES",
    "N_STATES",
    "FeatureParams",
    "HandcraftedSwitch",
    "KheperaForagingEnv",
    "ModuleParams",
    "RandomAdmissible",
    "admissible",
    "admissible_modules",
    "features_of",
    "judge_khepera",
    "make_khepera",
    "register_env",
    "state_index",
    "state_indices",
]
