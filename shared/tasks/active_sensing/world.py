"""The true world of the active-sensing task: the robot's biased walk, its head, the camera's
detections, the rolling ball and the kick. Pure functions over small state; the env holds it.

Nothing here is seen by the robot's software except through :func:`detect` (what a camera frame
reports) and the commanded motion (its odometry).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from shared.tasks.active_sensing.estimators import clip_scalar, wrap, wrap_angle
from shared.tasks.active_sensing.params import BALL, WorldParams


@dataclasses.dataclass(frozen=True)
class WalkBias:
    """The per-episode bias of a worn robot: forward gain, sideways gain, turn drift per cm."""

    forward_gain: float
    side_gain: float
    turn_gain: float
    drift_per_cm: float  # radians of heading lost per cm walked

    @staticmethod
    def draw(world: WorldParams, rng: np.random.Generator) -> WalkBias:
        b = world.motion_bias
        turn = math.radians(world.turn_speed_deg)
        g = rng.normal(size=4)
        turn_gain = 1.0 + world.turn_bias * float(g[2])
        return WalkBias(
            1.0 + b * float(g[0]),
            1.0 + b * float(g[1]),
            turn_gain,
            b * turn / world.walk_speed * 0.1 * float(g[3]),
        )


def clip_command(
    world: WorldParams, forward: float, side: float, turn: float
) -> tuple[float, float, float]:
    """A walk command (cm/s, cm/s, rad/s) within the robot's speeds."""
    turn_max = math.radians(world.turn_speed_deg)
    return (
        clip_scalar(forward, -world.walk_speed / 2, world.walk_speed),
        clip_scalar(side, -world.side_speed, world.side_speed),
        clip_scalar(turn, -turn_max, turn_max),
    )


def walk(
    world: WorldParams,
    pose: np.ndarray,
    command: tuple[float, float, float],
    dt: float,
    bias: WalkBias,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """One frame of walking: the new true pose and the odometry (the commanded displacement in
    the robot frame, which is all the robot knows of its motion)."""
    forward, side, turn = command
    odometry = np.array([forward * dt, side * dt, turn * dt])
    noise = world.motion_noise * rng.normal(size=3)
    dx = odometry[0] * bias.forward_gain * (1.0 + noise[0])
    dy = odometry[1] * bias.side_gain * (1.0 + noise[1])
    dth = odometry[2] * bias.turn_gain * (1.0 + noise[2]) + bias.drift_per_cm * math.hypot(dx, dy)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    new = np.array(
        [pose[0] + c * dx - s * dy, pose[1] + s * dx + c * dy, wrap_angle(float(pose[2]) + dth)]
    )
    new[0] = clip_scalar(float(new[0]), -world.half_length - 30, world.half_length + 30)
    new[1] = clip_scalar(float(new[1]), -world.half_width - 30, world.half_width + 30)
    return new, odometry


def move_pan(world: WorldParams, pan: float, target: float, dt: float) -> float:
    """The head turns toward ``target`` at the pan speed, within +-pan_limit."""
    target = clip_scalar(target, -world.pan_limit, world.pan_limit)
    step = math.radians(world.pan_speed_deg) * dt
    return pan + clip_scalar(target - pan, -step, step)


@dataclasses.dataclass(frozen=True)
class Detection:
    target: int  # 0 = ball, 1..8 the landmarks (params.TARGET_NAMES)
    range: float  # cm
    bearing: float  # rad, from the body heading
    range_sd: float
    bearing_sd: float


def elevation(world: WorldParams, target: int, distance: float) -> float:
    """The angle above the camera's horizontal at which ``target`` appears at ``distance``:
    the tilt that centres it."""
    height = world.ball_radius if target == BALL else world.landmark_height
    return math.atan2(height - world.camera_height, max(distance, 1.0))


def detect(
    world: WorldParams,
    pose: np.ndarray,
    pan: float,
    tilt: float,
    positions: np.ndarray,
    visible: np.ndarray,
    rng: np.random.Generator,
) -> list[Detection]:
    """One camera frame: every target inside the view (pan and tilt) and range is reported with
    a probability falling with distance, with range and bearing noise growing with distance.
    ``positions`` [n, 2] are the true target positions (the ball first), ``visible`` [n] bool
    says which exist in the world now."""
    x, y, heading = (float(v) for v in pose)
    rel_x, rel_y = positions[:, 0] - x, positions[:, 1] - y
    ranges = np.hypot(rel_x, rel_y)
    directions = np.arctan2(rel_y, rel_x)  # field frame
    off_axis = wrap(directions - (heading + pan))
    near = (np.abs(off_axis) < world.fov / 2) & (ranges > 1.0) & visible
    chance = rng.random(ranges.size)  # one draw per target every frame, seen or not
    half_vfov = world.vfov / 2
    out = []
    # Few targets pass the pan test; the rest of the view test is scalar for those few.
    for i in np.flatnonzero(near).tolist():
        distance = float(ranges[i])
        limit = world.ball_range if i == BALL else world.landmark_range
        if distance >= limit or abs(elevation(world, i, distance) - tilt) >= half_vfov:
            continue
        if chance[i] >= world.detect_prob * (1.0 - 0.5 * distance / limit):
            continue
        r_sd = world.range_noise * distance + world.range_noise_floor
        b_sd = math.radians(world.bearing_noise_deg + world.bearing_noise_growth * distance / 100)
        measured_range = max(1.0, distance + r_sd * float(rng.normal()))
        bearing = wrap_angle(float(directions[i]) - heading)
        measured_bearing = wrap_angle(bearing + b_sd * float(rng.normal()))
        out.append(Detection(i, measured_range, measured_bearing, r_sd, b_sd))
    return out


@dataclasses.dataclass(frozen=True)
class KickResult:
    outcome: str  # "goal" or "miss"
    miss_distance: float  # cm from the goal mouth where the ball left the field or stopped
    end: tuple[float, float]  # where the ball crossed the end line or stopped


def roll_kick(
    world: WorldParams,
    ball: np.ndarray,
    direction: float,
    speed: float,
    curve: float,
    dt: float = 0.02,
) -> KickResult:
    """Roll a kicked ball to its end: friction slows it, ``curve`` (cm/s^2 sideways, the hard
    world's uneven ground) bends it. A goal if it crosses x = +half_length between the posts;
    otherwise the miss distance is measured where it crosses the end line's extension (the
    paper: "where the ball hits the border on the goal side"), or, if it stops or leaves by a
    side line first, from that point to the nearer post."""
    x, y = float(ball[0]), float(ball[1])
    vx, vy = speed * math.cos(direction), speed * math.sin(direction)
    length, width, mouth = world.half_length, world.half_width, world.goal_half_width
    for _ in range(int(60.0 / dt)):
        v = math.hypot(vx, vy)
        if v < 1.0:
            break
        ax = -world.ball_friction * vx / v - curve * vy / v
        ay = -world.ball_friction * vy / v + curve * vx / v
        nx, ny = x + vx * dt, y + vy * dt
        if nx >= length:
            t = (length - x) / (nx - x)
            cross = y + t * (ny - y)
            if abs(cross) <= mouth:
                return KickResult("goal", 0.0, (length, cross))
            return KickResult("miss", abs(cross) - mouth, (length, cross))
        x, y = nx, ny
        if abs(y) >= width or x <= -length:
            break
        vx, vy = vx + ax * dt, vy + ay * dt
    post_y = math.copysign(mouth, y) if abs(y) > mouth else y
    return KickResult("miss", math.hypot(length - x, y - post_y), (x, y))
