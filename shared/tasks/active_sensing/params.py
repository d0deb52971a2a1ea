"""Every number of the active-sensing world, in one frozen dataclass (cm, s, degrees).

The field is the 2004 four-legged league's (440 x 290 cm inside the lines, goals 60 cm wide);
the robot an AIBO-like walker. Where the paper gives no number (noise levels, speeds of a worn
robot, the camera's range) the value is a plausible one for an ERS-7 and says so. The harder
world standing in for the real robots (``zenrl/ActiveSensingHard-v0``) is :data:`HARD_WORLD`:
the same dataclass with more noise and a curving ball.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

# The nine sensing targets, in action order: the ball, the six markers, the two goals.
TARGET_NAMES = (
    "ball",
    "marker_centre_left", "marker_centre_right",
    "marker_opp_left", "marker_opp_right",
    "marker_own_left", "marker_own_right",
    "goal_opponent", "goal_own",
)  # fmt: skip
N_TARGETS = len(TARGET_NAMES)
BALL = 0


@dataclasses.dataclass(frozen=True)
class WorldParams:
    """The active-sensing world. The robot attacks the goal at x = +half_length."""

    # -- field (the paper: 2004 four-legged league) --
    half_length: float = 220.0
    """Half the field's length inside the lines (440 cm)."""
    half_width: float = 145.0
    """Half its width (290 cm); the six markers stand on the lines y = +-half_width."""
    goal_half_width: float = 30.0
    """Half the goal mouth (60 cm)."""
    ball_radius: float = 4.2
    """8.4 cm ball."""
    # -- robot body and walk --
    walk_speed: float = 30.0
    """Forward speed (about 0.3 m/s)."""
    side_speed: float = 15.0
    """Sideways walking speed."""
    turn_speed_deg: float = 90.0
    """Turning rate on the spot."""
    motion_noise: float = 0.15
    """Relative sd of each motion component, per frame."""
    motion_bias: float = 0.15
    """Sd of the per-episode bias of the walk (the paper's worn joints): forward gain, and a
    turn drift of this fraction of the turn speed per unit of forward motion."""
    turn_bias: float = 0.08
    """Sd of the per-episode gain error of turning (a worn robot turns too far or too little)."""
    body_radius: float = 11.0
    """Legs and body: a ball closer than this (centre to edge) outside the mouth is touched."""
    mouth_distance: float = 15.0
    """Robot centre to the ball's centre when the ball sits under the chin."""
    mouth_depth: float = 5.0
    """The ball is grabbed if it lies within this of the mouth point along the heading ..."""
    mouth_half_width: float = 5.0
    """... and within this sideways."""
    # -- head and camera (ERS-7: 56.9 x 45.2 degree field of view) --
    fov_deg: float = 56.9
    """Horizontal field of view."""
    vfov_deg: float = 45.2
    """Vertical field of view. The tilt follows the looked-at object, so a close ball pulls the
    view down below the landmarks (and looking at a landmark loses a close ball)."""
    camera_height: float = 20.0
    """Camera height above the ground."""
    landmark_height: float = 25.0
    """Height of the markers' and goals' coloured parts."""
    pan_limit_deg: float = 88.0
    """Head pan range +-88 degrees."""
    pan_speed_deg: float = 240.0
    """Head pan speed (finite: a sweep across the field takes most of a second)."""
    ball_range: float = 300.0
    """The ball is detected up to this distance; markers and goals up to ``landmark_range``."""
    landmark_range: float = 550.0
    """Landmark detection range (the field's diagonal is 526 cm)."""
    detect_prob: float = 0.9
    """Detection probability at zero range; it falls linearly to half of that at full range."""
    range_noise: float = 0.05
    """Range sd as a fraction of the range ..."""
    range_noise_floor: float = 2.0
    """... plus this floor."""
    bearing_noise_deg: float = 2.0
    """Bearing sd at zero range; grows by ``bearing_noise_growth`` per metre."""
    bearing_noise_growth: float = 0.5
    """Extra bearing sd (degrees) per metre of range."""
    init_pose_sd: float = 40.0
    """The robot is put down by hand: sd of its initial position belief (cm) ..."""
    init_heading_sd_deg: float = 15.0
    """... and of its heading; the truth is drawn from that belief."""
    # -- ball and kicks --
    ball_friction: float = 60.0
    """Rolling deceleration (cm/s^2)."""
    ball_curve: float = 0.0
    """Uneven ground: sd of a per-episode sideways acceleration (cm/s^2) that curves the ball."""
    kick_speed: float = 230.0
    """Mean kick speed; a kick rolls about speed^2 / (2 friction) = 4.4 m."""
    kick_speed_noise: float = 25.0
    """Sd of the kick speed."""
    kick_direction_noise_deg: float = 1.5
    """Sd of the kick direction about the heading (straight) or +-90 degrees (head kicks). At
    3 degrees a long head kick misses whatever the robot knows, and even an oracle-triggered
    sensing rule scores fewer goals (docs/results/active_sensing.md)."""

    def __post_init__(self) -> None:
        positive = (
            "half_length",
            "half_width",
            "goal_half_width",
            "ball_radius",
            "walk_speed",
            "turn_speed_deg",
            "fov_deg",
            "vfov_deg",
            "camera_height",
            "pan_speed_deg",
            "ball_range",
            "landmark_range",
            "ball_friction",
            "kick_speed",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"world.{name} must be finite and > 0, got {value!r}")
        if not 0.0 < self.detect_prob <= 1.0:
            raise ValueError(f"world.detect_prob must lie in (0, 1], got {self.detect_prob}")
        if self.goal_half_width >= self.half_width:
            raise ValueError("world.goal_half_width must be below world.half_width")

    @property
    def fov(self) -> float:
        return math.radians(self.fov_deg)

    @property
    def vfov(self) -> float:
        return math.radians(self.vfov_deg)

    @property
    def pan_limit(self) -> float:
        return math.radians(self.pan_limit_deg)

    def landmarks(self) -> np.ndarray:
        """Field positions [8, 2] of targets 1..8: markers at (0, +-w) and (+-l, +-w), goals at
        (+-l, 0) ("left" is +y seen from the own half, attacking +x)."""
        length, width = self.half_length, self.half_width
        return np.array([
            (0.0, width), (0.0, -width), (length, width), (length, -width),
            (-length, width), (-length, -width), (length, 0.0), (-length, 0.0),
        ])  # fmt: skip

    @property
    def goal_centre(self) -> np.ndarray:
        return np.array([self.half_length, 0.0])


HARD_WORLD = dict(
    motion_noise=0.2,
    motion_bias=0.2,
    turn_bias=0.1,
    range_noise=0.08,
    bearing_noise_deg=3.0,
    bearing_noise_growth=1.0,
    detect_prob=0.85,
    ball_curve=30.0,
    kick_direction_noise_deg=4.0,
    kick_speed_noise=35.0,
)
"""The harder world standing in for the real robots: uneven ground curves the ball, the walk is
noisier and more biased, vision noisier and less reliable."""


def world_params(
    value: WorldParams | Mapping[str, Any] | None, base: Mapping[str, Any] | None = None
) -> WorldParams:
    """A :class:`WorldParams` from itself, a TOML table of its fields or None (the defaults),
    over ``base`` overrides (the hard world's)."""
    if isinstance(value, WorldParams):
        return value
    if value is not None and not isinstance(value, Mapping):
        raise ValueError(
            f"world must be a table of parameters (TOML: world = {{kick_speed = "
            f"250}}), not {type(value).__name__} {value!r}"
        )
    fields = {f.name for f in dataclasses.fields(WorldParams)}
    merged = dict(base or {}, **dict(value or {}))
    unknown = sorted(set(merged) - fields)
    if unknown:
        raise ValueError(f"unknown world parameters {unknown}; known: {sorted(fields)}")
    return WorldParams(**{k: float(v) for k, v in merged.items()})
