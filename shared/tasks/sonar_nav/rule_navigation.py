"""RuleNavigation, the paper's hand-written program (Section 4.1, Fig. 14), as a controller.

It acts from the observation only: the odometric goal offset (``GOAL_SLICE``) and the front-view
ping's raw ranges (``SONAR_SLICE``). It aims at the goal; when an obstacle lies within 35 cm
where it is about to move, it builds the nine-value table, compares the right, middle and left
thirds and steps around on the freer side for a few moves before aiming at the goal again.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from shared.tasks.sonar_nav.discretize import NINE_SENSORS, sonar_bins
from shared.tasks.sonar_nav.env import GOAL_SLICE, SONAR_SLICE

LEFT, STRAIGHT, RIGHT = 0, 1, 2
TURN_OF = {LEFT: 1, STRAIGHT: 0, RIGHT: -1}
"""Heading change of each action in units of the 30 deg turn (counter-clockwise positive)."""
# Which entries of the nine-value table (index 4 = straight ahead, 22.5 deg apart) guard each
# move. NEAR: within ~15 deg of the new heading, where anything inside the 35 cm bin lies on
# the body's swept path. WIDE: 30-45 deg off it, where only the closest bin (< 20 cm) does.
NEAR = {LEFT: (5, 6), STRAIGHT: (3, 4, 5), RIGHT: (2, 3)}
WIDE = {LEFT: (4, 7), STRAIGHT: (2, 6), RIGHT: (1, 4)}
OTHER_SIDE = {LEFT: RIGHT, RIGHT: LEFT}


class RuleNavigationController:
    """Turn toward the goal and move; sidestep an obstacle on the freer side (Fig. 14).

    ``aim_deg``: the goal bearing beyond which the robot turns (half the 30 deg turn, so the
    turn that leaves the goal nearest straight ahead is chosen). ``blocked_bin``: an obstacle
    counts when its range bin is below this (2: closer than 35 cm). ``avoid_moves``: how many
    moves a sidestep lasts - a turn away, then straight on while the way is clear.
    """

    def __init__(
        self,
        aim_deg: float = 15.0,
        blocked_bin: int = 2,
        avoid_moves: int = 2,
        step_length: float = 0.20,
        turn_deg: float = 30.0,
    ) -> None:
        self.aim = math.radians(aim_deg)
        self.blocked_bin = blocked_bin
        self.avoid_moves = avoid_moves
        self.step_length = step_length
        self.turn = math.radians(turn_deg)
        self.reset()

    def reset(self) -> None:
        self._avoid_left = 0  # moves left in the current sidestep
        self._side = 0  # +1 left, -1 right: the side of the latest sidestep, 0 before any

    def act(self, obs: Any, rng: np.random.Generator) -> int:
        obs = np.asarray(obs, dtype=np.float64)
        dx, dy = float(obs[GOAL_SLICE][0]), float(obs[GOAL_SLICE][1])
        ranges = obs[SONAR_SLICE][list(NINE_SENSORS)]  # right to left, -90..+90 deg
        table = sonar_bins(ranges)
        aim = self._aim(dx, dy)

        if self._avoid_left > 0:
            # Turned away already: straight on while that is clear, else turn further away.
            self._avoid_left -= 1
            away = LEFT if self._side > 0 else RIGHT
            return self._first_clear((STRAIGHT, away, OTHER_SIDE[away]), table, ranges)
        if self._clear(aim, table):
            return aim
        away = self._start_sidestep(table, dy)
        return self._first_clear((away, STRAIGHT, OTHER_SIDE[away]), table, ranges)

    def _aim(self, dx: float, dy: float) -> int:
        """The action that leaves the goal nearest straight ahead; close in, nearest the goal."""
        if math.hypot(dx, dy) < 2.0 * self.step_length:
            ends = {
                a: math.hypot(
                    dx - self.step_length * math.cos(self.turn * t),
                    dy - self.step_length * math.sin(self.turn * t),
                )
                for a, t in TURN_OF.items()
            }
            return min(ends, key=lambda a: ends[a])
        bearing = math.atan2(dy, dx)
        if bearing > self.aim:
            return LEFT
        if bearing < -self.aim:
            return RIGHT
        return STRAIGHT

    def _clear(self, action: int, table: np.ndarray) -> bool:
        near, wide = table[list(NEAR[action])], table[list(WIDE[action])]
        return bool(near.min() >= self.blocked_bin and wide.min() >= 1)

    def _first_clear(self, order: tuple[int, ...], table: np.ndarray, ranges: np.ndarray) -> int:
        """The first clear action in ``order``; boxed in, the one with the most room ahead."""
        for action in order:
            if self._clear(action, table):
                return action
        return max(order, key=lambda a: float(ranges[list(NEAR[a])].min()))

    def _start_sidestep(self, table: np.ndarray, dy: float) -> int:
        """Read the table: the freer of the right and left thirds (the middle is blocked)."""
        right, left = int(table[0:3].min()), int(table[6:9].min())
        if left != right:
            side = 1 if left > right else -1
        elif self._side != 0:
            side = self._side  # keep to the side already chosen, or the robot dithers
        else:
            side = -1 if dy < 0.0 else 1  # toward the goal, left when it is dead ahead
        self._side = side
        self._avoid_left = self.avoid_moves - 1
        return LEFT if side > 0 else RIGHT
