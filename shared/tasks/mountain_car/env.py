"""gymnasium's MountainCar-v0 with one task argument more: where episodes start.

``starts="standard"`` is MountainCar-v0 itself (position uniform in [-0.6, -0.4], velocity 0,
the same draws from the same seeded ``np_random``). ``starts="uniform"`` draws the start state
uniformly over the state space below the goal, so that training data covers it (a usual choice
for batch RL on this problem): from the valley an exploring policy rarely reaches the hill top
within 200 steps, so a learner trained only there sees almost no goal and its values stay flat.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from gymnasium.envs.classic_control.mountain_car import MountainCarEnv

ENV_ID = "zenrl/MountainCar-v0"
MAX_EPISODE_STEPS = 200  # MountainCar-v0's time limit
OBS_NAMES = ("position", "velocity")

Starts = Literal["standard", "uniform"]


class MountainCarStartsEnv(MountainCarEnv):
    """MountainCar-v0's dynamics and reward; reset draws from the ``starts`` distribution."""

    def __init__(self, render_mode: str | None = None, starts: Starts = "standard") -> None:
        if starts not in ("standard", "uniform"):
            raise ValueError(f"starts must be 'standard' or 'uniform', got {starts!r}")
        super().__init__(render_mode=render_mode)
        self.starts = starts

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if self.starts == "standard":
            return super().reset(seed=seed, options=options)
        super().reset(seed=seed, options=options)  # seeds np_random; its state is replaced
        position = float(self.np_random.uniform(self.min_position, self.goal_position))
        velocity = float(self.np_random.uniform(-self.max_speed, self.max_speed))
        self.state = (position, velocity)  # step() unpacks it; its own reset stores an array
        return np.array(self.state, dtype=np.float32), {}
