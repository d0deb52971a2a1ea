"""The robot's body and the ball (Kwok and Fox's AIBO, Fig. 2): a touch that fumbles the ball,
the grab that lowers the chin on it, and the kick that follows."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from shared.tasks.active_sensing import estimators as est
from shared.tasks.active_sensing.motion import KICK_OFFSETS
from shared.tasks.active_sensing.params import WorldParams
from shared.tasks.active_sensing.world import roll_kick


def _in_body_frame(pose: np.ndarray, ball: np.ndarray) -> tuple[float, float]:
    """The ball's offset ahead of and beside the robot."""
    rel = ball - pose[:2]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]


def touches_ball(
    w: WorldParams, pose: np.ndarray, ball: np.ndarray, ball_velocity: np.ndarray
) -> bool:
    """A leg or the chest touches the true ball (anywhere but under the chin)."""
    if float(np.hypot(*(ball - pose[:2]))) >= w.body_radius + w.ball_radius:
        return False
    if float(np.hypot(*ball_velocity)) > 20.0:  # a ball kicked by the opponent
        return False  # rolls past: only the robot's own approach can fumble it
    ahead, aside = _in_body_frame(pose, ball)
    in_mouth = abs(ahead - w.mouth_distance) <= w.mouth_depth and abs(aside) <= w.mouth_half_width
    return not in_mouth


def grab_and_kick(
    w: WorldParams, pose: np.ndarray, ball: np.ndarray, dock: int, rng: np.random.Generator
) -> tuple[str, dict[str, Any], np.ndarray | None]:
    """The grab's outcome, its info and where the kicked ball ends (None: it missed the mouth).
    The kick's direction, speed and curve are drawn from ``rng``, in that order."""
    ahead, aside = _in_body_frame(pose, ball)
    if abs(ahead - w.mouth_distance) > w.mouth_depth or abs(aside) > w.mouth_half_width:
        return "failed_grab", {"cause": "missed"}, None
    to_goal = w.goal_centre - ball
    aim = pose[2] + KICK_OFFSETS[dock] - math.atan2(to_goal[1], to_goal[0])
    direction = (
        pose[2] + KICK_OFFSETS[dock] + math.radians(w.kick_direction_noise_deg) * rng.normal()
    )
    speed = max(20.0, w.kick_speed + w.kick_speed_noise * rng.normal())
    curve = w.ball_curve * rng.normal()
    kick = roll_kick(w, ball, direction, speed, curve)
    info = {
        "miss_distance": kick.miss_distance,
        "kick": int(dock),
        "aim_error_deg": math.degrees(float(est.wrap(aim))),
        "kick_distance": float(np.hypot(*to_goal)),
    }
    return kick.outcome, info, np.array(kick.end)


def terminal_reward(outcome: str, miss_distance: float) -> float:
    if outcome == "goal":
        return 4.0
    if outcome == "miss":
        return 1.5 - 1.4 * min(miss_distance, 50.0) / 50.0
    if outcome in ("failed_grab", "lost"):
        return -5.0
    return 0.0
