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
    point: tuple[float, float]  # robot centre at docking
    heading: float  # robot heading at docking


# The controller runs every camera frame on two-element vectors, so it works in Python floats:
# numpy's per-call overhead on arrays this small costs more than the arithmetic.


def docking_options(world: WorldParams, ball: np.ndarray) -> list[Dock]:
    """The three docking positions for a ball estimated at ``ball`` [2]."""
    bx, by = float(ball[0]), float(ball[1])
    to_goal = math.atan2(world.goal_centre[1] - by, world.goal_centre[0] - bx)
    back = world.mouth_distance
    out = []
    for kind, offset in enumerate(KICK_OFFSETS):
        heading = wrap_angle(to_goal - offset)
        point = (bx - back * math.cos(heading), by - back * math.sin(heading))
        out.append(Dock(kind, point, heading))
    return out


def dock_cost(x: float, y: float, theta: float, dock: Dock) -> float:
    return math.hypot(dock.point[0] - x, dock.point[1] - y) + TURN_COST * abs(
        wrap_angle(dock.heading - theta)
    )


def choose_dock(pose: np.ndarray, options: list[Dock], current: int | None) -> int:
    x, y, theta = (float(v) for v in pose)
    costs = [dock_cost(x, y, theta, d) for d in options]
    best = min(range(len(costs)), key=costs.__getitem__)
    if current is not None and costs[best] > HYSTERESIS * costs[current]:
        return current
    return best


def walk_command(
    world: WorldParams, pose: np.ndarray, ball: np.ndarray, dock: Dock
) -> tuple[tuple[float, float, float], bool]:
    """(forward, side, turn) in the robot frame toward ``dock``, and whether to grab now."""
    x, y, theta = (float(v) for v in pose)
    bx, by = float(ball[0]), float(ball[1])
    ux, uy = (
        math.cos(dock.heading),
        math.sin(dock.heading),
    )  # the docking direction; normal (-uy, ux)
    rx, ry = x - bx, y - by
    along, across = rx * ux + ry * uy, -rx * uy + ry * ux  # along < 0: behind the ball
    heading_error = wrap_angle(dock.heading - theta)
    on_line = along < 0.0 and abs(across) < 4.0 and abs(heading_error) < math.radians(15)
    gap = -along - world.mouth_distance  # how far the chin still is from the ball
    if on_line and -along < world.mouth_distance + STAGING + 6.0:
        if gap <= 0.5 and abs(heading_error) < math.radians(5) and abs(across) < 2.5:
            return (0.0, 0.0, 0.0), True
        forward = max(0.0, min(world.walk_speed * 0.5, 2.0 * gap + 3.0))
        side = clip_scalar(-1.5 * across, -world.side_speed, world.side_speed)
        return (forward, side, 3.0 * heading_error), False
    back = world.mouth_distance + STAGING
    gx, gy = bx - back * ux - x, by - back * uy - y  # to the staging point
    distance = math.hypot(gx, gy)
    speed = min(world.walk_speed, 2.0 * distance + 5.0) / max(distance, 1e-6)
    vx, vy = gx * speed, gy * speed
    d_ball = math.hypot(rx, ry)
    if d_ball < AVOID_RADIUS:  # off the approach line and too near: step away from the ball
        push = (AVOID_RADIUS - d_ball) * 2.0 / max(d_ball, 1e-6)
        vx, vy = vx + push * rx, vy + push * ry
    face = dock.heading if distance < 40.0 else math.atan2(gy, gx)
    c, s = math.cos(theta), math.sin(theta)
    return (c * vx + s * vy, -s * vx + c * vy, 3.0 * wrap_angle(face - theta)), False


def head_target(world: WorldParams, pose: np.ndarray, positions: np.ndarray, target: int) -> float:
    """The pan that points the camera at the estimated position of ``target`` (0 the ball,
    1..8 the landmarks) seen from the estimated pose, within the pan range."""
    rel = positions[target] - pose[:2]
    bearing = wrap_angle(math.atan2(rel[1], rel[0]) - float(pose[2]))
    return clip_scalar(bearing, -world.pan_limit, world.pan_limit)


def relative_bearings(pose: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """The estimated bearing [9] of every target from the body heading (unclipped)."""
    rel = positions - pose[:2]
    return np.asarray(wrap(np.arctan2(rel[:, 1], rel[:, 0]) - pose[2]), float)


__all__ = [
    "BALL",
    "KICK_OFFSETS",
    "Dock",
    "choose_dock",
    "docking_options",
    "head_target",
    "relative_bearings",
    "walk_command",
]
