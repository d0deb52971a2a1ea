"""Two-arm robot tetherball (reps-tetherball paper): ``zenrl/Tetherball-v0`` and its players.

The learned player is a ``reps`` learner's linear-Gaussian policy over DMP parameters, started
from the analytical player's demonstrations (:mod:`.demonstrations`); the hand-crafted side is
the ``analytical`` controller, which takes over the env's turn (:meth:`.env.TetherballEnv.
use_analytical_player`) and strokes closed-loop from the camera's estimates.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from shared.tasks.base import Outcome, TaskSpec, register_once
from shared.tasks.tetherball.demonstrations import record_demonstrations
from shared.tasks.tetherball.env import ENV_ID, TetherballEnv
from shared.tasks.tetherball.players import AnalyticalSettings

MAX_EPISODE_STEPS = 1  # one turn


def register_env() -> None:
    register_once(ENV_ID, "shared.tasks.tetherball.env:TetherballEnv", MAX_EPISODE_STEPS)


register_env()


def make_tetherball(**kwargs: Any) -> gym.Env:
    return gym.make(ENV_ID, **kwargs)


class AnalyticalController:
    """The analytical player behind the Controller interface: it hands the env its settings
    once, then returns a placeholder action the env ignores."""

    def __init__(self, env: gym.Env, **settings: Any) -> None:
        unwrapped = env.unwrapped
        if not isinstance(unwrapped, TetherballEnv):
            raise TypeError(f"the analytical player plays zenrl/Tetherball-v0, not {unwrapped}")
        unwrapped.use_analytical_player(AnalyticalSettings(**settings))
        shape = env.action_space.shape or ()
        self._action = np.zeros(shape, np.float32)

    def reset(self) -> None:
        pass

    def act(self, obs: Any, rng: np.random.Generator) -> np.ndarray:
        return self._action


def judge_tetherball(
    terminated: bool, truncated: bool, info: Mapping[str, Any], episode_return: float
) -> Outcome:
    outcome = str(info.get("outcome", "miss"))
    return Outcome(outcome, outcome == "hit")


TETHERBALL = TaskSpec(
    name="tetherball",
    make_env=make_tetherball,
    controllers={"analytical": AnalyticalController},
    judge=judge_tetherball,
    description="Robot tetherball: one turn of a series-elastic arm (zenrl/Tetherball-v0)",
    demonstrations=record_demonstrations,
)

__all__ = ["ENV_ID", "TETHERBALL", "AnalyticalController", "TetherballEnv", "make_tetherball"]
