"""The opponent experiment (the paper's Section V-A, last part): a randomly placed opponent
walks straight to the ball and kicks it as soon as it reaches it; the robot should not be
looking away when that happens, or it loses the rolling ball. The opponent's body (a robot like
ours, ``body_radius``) hides the ball when it stands in the line of sight.

What the robot knows of opponents (Section V-A's extra features), kept by :class:`OpponentInfo`:
``o_d``, the distance from the ball of the closest opponent it has *seen* (positive
information), and ``o_u``, how far from the ball any *unseen* opponent must be (negative
information: the ball was in view and no opponent was, so none is within the visible area
around the ball). Both shrink at the opponent's top speed while the robot looks elsewhere.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from shared.tasks.active_sensing.params import WorldParams

FAR = 500.0  # cm: "no opponent known anywhere near"
REACH = 15.0  # cm from the opponent's centre to the ball when it kicks
RESTITUTION = 0.6  # the field's border walls give back this much of the ball's speed


@dataclasses.dataclass(frozen=True)
class Opponent:
    position: np.ndarray  # [2]
    kicked: bool


def opponent_walk(
    world: WorldParams,
    opponent: Opponent,
    ball: np.ndarray,
    speed: float,
    dt: float,
    rng: np.random.Generator,
) -> tuple[Opponent, np.ndarray | None]:
    """One frame: walk straight at the ball; on reaching it, kick it along the walking
    direction (noisy) and stop. Returns the opponent and the kicked ball's velocity, if any."""
    if opponent.kicked:
        return opponent, None
    rel = ball - opponent.position
    distance = float(np.hypot(*rel))
    if distance <= REACH:
        heading = math.atan2(rel[1], rel[0]) + math.radians(10.0) * float(rng.normal())
        kick = max(50.0, 0.8 * world.kick_speed + world.kick_speed_noise * float(rng.normal()))
        velocity = kick * np.array([math.cos(heading), math.sin(heading)])
        return Opponent(opponent.position.copy(), True), velocity
    step = min(speed * dt, distance - REACH)
    return Opponent(opponent.position + rel / distance * step, False), None


def hides(viewer: np.ndarray, body: np.ndarray, target: np.ndarray, radius: float) -> bool:
    """Whether a body of ``radius`` at ``body`` [2] stands in the line of sight from ``viewer``
    [2] to ``target`` [2] (a robot hides a ball behind it, on the ground)."""
    sight_x, sight_y = float(target[0] - viewer[0]), float(target[1] - viewer[1])
    to_x, to_y = float(body[0] - viewer[0]), float(body[1] - viewer[1])
    sight = math.hypot(sight_x, sight_y)
    if sight < 1e-9:
        return False
    along = (to_x * sight_x + to_y * sight_y) / sight  # the body's distance along the sight line
    if not 0.0 < along < sight:
        return False
    return abs(to_x * sight_y - to_y * sight_x) / sight < radius


def roll_free(
    world: WorldParams, ball: np.ndarray, velocity: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """A rolling ball slowed by friction, bouncing off the border walls of the field."""
    speed = float(np.hypot(*velocity))
    if speed < 1.0:
        return ball, np.zeros(2)
    velocity = velocity * max(0.0, speed - world.ball_friction * dt) / speed
    position = ball + velocity * dt
    for axis, limit in ((0, world.half_length), (1, world.half_width)):
        if abs(position[axis]) > limit:
            position[axis] = math.copysign(2 * limit, position[axis]) - position[axis]
            velocity[axis] = -RESTITUTION * velocity[axis]
    return position, velocity


def view_clearance(world: WorldParams, ball_range: float, ball_offset: float) -> float:
    """How far around a ball seen at ``ball_range`` and ``ball_offset`` rad from the view's
    centre the camera sees the ground: the distance to the nearer side of the view cone or to
    the end of its range. No opponent seen in that frame means none is that close."""
    side = ball_range * math.sin(max(0.0, world.fov / 2 - abs(ball_offset)))
    return max(0.0, min(side, world.landmark_range - ball_range))


@dataclasses.dataclass(frozen=True)
class OpponentInfo:
    seen_distance: float = FAR  # o_d
    unseen_clearance: float = 0.0  # o_u

    def decay(self, speed: float, dt: float) -> OpponentInfo:
        return OpponentInfo(
            max(0.0, self.seen_distance - speed * dt), max(0.0, self.unseen_clearance - speed * dt)
        )

    def saw_opponent(self, distance_to_ball: float) -> OpponentInfo:
        return OpponentInfo(min(distance_to_ball, FAR), self.unseen_clearance)

    def saw_ball_alone(self, clearance: float) -> OpponentInfo:
        return OpponentInfo(self.seen_distance, max(self.unseen_clearance, min(clearance, FAR)))
