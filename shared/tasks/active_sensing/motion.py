"""The fixed motion controller of the paper's Fig. 2(b), from the mean estimates only.

It walks the robot to one of three docking positions at the ball: behind it facing the goal
(then a straight kick), or beside it with the goal to the robot's left or right (then a head
kick that sends the ball 90 degrees sideways). It picks the docking position that is cheapest to
reach (distance plus a turning cost), keeps it unless another becomes much cheaper, comes in
along the docking heading past a staging point so that its legs stay off the ball, and asks to
grab when the ball should sit under its chin. Nothing here is learned: the learner chooses only
where the head looks (:func:`head_target`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from shared.tasks.active_sensing.estimators import clip_scalar, wrap, wrap_angle
from shared.tasks.active_sensing.params import BALL, WorldParams

KICK_OFFSETS = (0.0, math.pi / 2, -math.pi / 2)  # straight, left head kick, right head kick
STAGING = 18.0  # cm behind the docking point: where the final straight approach starts
AVOID_RADIUS = 32.0  # cm: keep the body this far from the ball's estimate off the approach line
TURN_COST = 25.0  # cm of walking that one radian of turning is worth when choosing a dock
HYSTERESIS = 0.75  # switch dock only if the new one costs less than this fraction


@dataclasses.dataclass(frozen=True)
class Dock:
    kind: int  # index into KICK_OFFSETS
    point: np.ndarray  # robot centre at docking [2]
    heading: float  # robot heading at docking


def docking_options(world: WorldParams, ball: np.ndarray) -> list[Dock]:
    """The three docking positions for a ball estimated at ``ball`` [2]."""
    to_goal = math.atan2(world.goal_centre[1] - ball[1], world.goal_centre[0] - ball[0])
    out = []
    for kind, offset in enumerate(KICK_OFFSETS):
        heading = wrap_angle(to_goal - offset)
        unit = np.array([math.cos(heading), math.sin(heading)])
        out.append(Dock(kind, ball - world.mouth_distance * unit, heading))
    return out


def dock_cost(pose: np.ndarray, dock: Dock) -> float:
    return float(np.hypot(*(dock.point - pose[:2]))) + TURN_COST * abs(
        wrap_angle(dock.heading - float(pose[2]))
    )


def choose_dock(pose: np.ndarray, options: list[Dock], current: int | None) -> int:
    costs = [dock_cost(pose, d) for d in options]
    best = int(np.argmin(costs))
    if current is not None and costs[best] > HYSTERESIS * costs[current]:
        return current
    return best


def walk_command(world: WorldParams, pose: np.ndarray, ball: np.ndarray, dock: Dock
                 ) -> tuple[tuple[float, float, float], bool]:  # fmt: skip
    """(forward, side, turn) in the robot frame toward ``dock``, and whether to grab now."""
    unit = np.array([math.cos(dock.heading), math.sin(dock.heading)])
    normal = np.array([-unit[1], unit[0]])
    rel = pose[:2] - ball
    along, across = float(rel @ unit), float(rel @ normal)  # along < 0: behind the ball
    heading_error = wrap_angle(dock.heading - float(pose[2]))
    on_line = along < 0.0 and abs(across) < 4.0 and abs(heading_error) < math.radians(15)
    gap = -along - world.mouth_distance  # how far the chin still is from the ball
    if on_line and -along < world.mouth_distance + STAGING + 6.0:
        if gap <= 0.5 and abs(heading_error) < math.radians(5) and abs(across) < 2.5:
            return (0.0, 0.0, 0.0), True
        forward = max(0.0, min(world.walk_speed * 0.5, 2.0 * gap + 3.0))
        side = clip_scalar(-1.5 * across, -world.side_speed, world.side_speed)
        return (forward, side, 3.0 * heading_error), False
    target = ball - (world.mouth_distance + STAGING) * unit
    goal = target - pose[:2]
    distance = float(np.hypot(*goal))
    velocity = goal / max(distance, 1e-6) * min(world.walk_speed, 2.0 * distance + 5.0)
    away = pose[:2] - ball
    d_ball = float(np.hypot(*away))
    if d_ball < AVOID_RADIUS:  # off the approach line and too near: step away from the ball
        velocity = velocity + (AVOID_RADIUS - d_ball) * 2.0 * away / max(d_ball, 1e-6)
    face = dock.heading if distance < 40.0 else math.atan2(goal[1], goal[0])
    c, s = math.cos(pose[2]), math.sin(pose[2])
    forward, side = c * velocity[0] + s * velocity[1], -s * velocity[0] + c * velocity[1]
    return (float(forward), float(side), 3.0 * wrap_angle(face - float(pose[2]))), False


def head_target(world: WorldParams, pose: np.ndarray, positions: np.ndarray, target: int
                ) -> float:  # fmt: skip
    """The pan that points the camera at the estimated position of ``target`` (0 the ball,
    1..8 the landmarks) seen from the estimated pose, within the pan range."""
    rel = positions[target] - pose[:2]
    bearing = wrap_angle(math.atan2(rel[1], rel[0]) - float(pose[2]))
    return clip_scalar(bearing, -world.pan_limit, world.pan_limit)


def relative_bearings(pose: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """The estimated bearing [9] of every target from the body heading (unclipped)."""
    rel = positions - pose[:2]
    return np.asarray(wrap(np.arctan2(rel[:, 1], rel[:, 0]) - pose[2]), float)


__all__ = ["BALL", "KICK_OFFSETS", "Dock", "choose_dock", "docking_options", "head_target",
           "relative_bearings", "walk_command"]  # fmt: skip
