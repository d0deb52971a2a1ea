"""The paper's two hand-tuned sensing strategies (Section V-A), from the observation only.

Both keep the camera on the ball, look only at the ball once it is closer than
``close_cm`` (30 cm, "to improve docking"), and otherwise look at landmarks whenever the
goal-orientation uncertainty ``H_bp`` exceeds a threshold:

- **panning** sweeps the head across every landmark within the pan range, one per decision,
  from one side to the other (a 180-degree sweep), then returns to the ball;
- **pointing** looks at a single landmark, alternating between the one closest to straight
  ahead and the second closest ("switching between markers increases the information gained").

The thresholds are "tuned to give optimal performance": ``zenrl tune`` searches them and the
best values travel with the policy name (``pointing:threshold=1.2``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from shared.tasks.active_sensing.env import (
    OBS_BALL_DISTANCE,
    OBS_BEARINGS,
    OBS_H_GOAL_ANGLE,
    OBS_PAN,
)
from shared.tasks.active_sensing.params import BALL

PAN_REACH = np.radians(88.0 + 56.9 / 2)  # a landmark this far off the heading can still be seen


def _landmarks_in_reach(obs: np.ndarray) -> np.ndarray:
    """Targets 1..8 the head can turn to see, as indices into the action space."""
    bearings = np.asarray(obs[OBS_BEARINGS], float)[1:]
    return np.flatnonzero(np.abs(bearings) < PAN_REACH) + 1


class PointingPolicy:
    """Look at the ball; above the threshold look at the closest (then the second-closest)
    landmark by relative angle."""

    def __init__(self, threshold: float = 1.0, close_cm: float = 30.0) -> None:
        self.threshold, self.close_cm = float(threshold), float(close_cm)
        self._second = False

    def reset(self) -> None:
        self._second = False

    def act(self, obs: Any, rng: np.random.Generator) -> int:
        obs = np.asarray(obs, float)
        if obs[OBS_BALL_DISTANCE] < self.close_cm or obs[OBS_H_GOAL_ANGLE] <= self.threshold:
            return BALL
        candidates = _landmarks_in_reach(obs)
        if candidates.size == 0:
            return BALL
        order = candidates[np.argsort(np.abs(obs[OBS_BEARINGS][candidates]), kind="stable")]
        pick = order[1] if self._second and order.size > 1 else order[0]
        self._second = not self._second
        return int(pick)


class PanningPolicy:
    """Look at the ball; above the threshold sweep the head over every landmark in reach."""

    def __init__(self, threshold: float = 1.0, close_cm: float = 30.0) -> None:
        self.threshold, self.close_cm = float(threshold), float(close_cm)
        self._sweep: list[int] = []

    def reset(self) -> None:
        self._sweep = []

    def act(self, obs: Any, rng: np.random.Generator) -> int:
        obs = np.asarray(obs, float)
        if obs[OBS_BALL_DISTANCE] < self.close_cm:
            self._sweep = []
            return BALL
        if not self._sweep and obs[OBS_H_GOAL_ANGLE] > self.threshold:
            candidates = _landmarks_in_reach(obs)
            bearings = obs[OBS_BEARINGS][candidates]
            order = candidates[np.argsort(bearings, kind="stable")]
            if obs[OBS_PAN] > 0:  # start from the side the head already faces
                order = order[::-1]
            self._sweep = [int(t) for t in order]
        if self._sweep:
            return self._sweep.pop(0)
        return BALL


class FixedTarget:
    """Always look at one target (``ball``: the floor every strategy must clear)."""

    def __init__(self, target: int = BALL) -> None:
        self.target = int(target)

    def reset(self) -> None:
        pass

    def act(self, obs: Any, rng: np.random.Generator) -> int:
        return self.target
