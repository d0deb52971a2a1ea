"""The seven binary features of Table 2, the stuck time window, and the state encoding.

=====  =====================  ========================================================
bit    feature                'on' when (``FeatureParams`` holds every threshold)
=====  =====================  ========================================================
f1     always                 always: explore's operating condition
f2     stick in view          any camera pixel darker than ``dark_grey``: the stick is
                              the only black thing taller than the camera's 5 cm horizon
f3     object near            a front IR sensor (0-5) reads above ``near_reading``
f4     stick near             at least ``near_stick_pixels`` dark pixels: the stick fills
                              that much of the image only when it is close
f5     stuck                  time window: over the last ``stuck_window`` steps the
                              wheels were commanded >= ``stuck_min_command`` of travel
                              but did < ``stuck_distance`` of it
f6     ball grasped           the gripper's object-presence sensor
f7     stick hit with ball    the goal, set by the env when the hit module lets a ball
                              go next to the stick
=====  =====================  ========================================================

The state index of a feature vector puts f_i in bit i - 1, so it lies in ``[0, 128)``; f1 is
always on, so every state that occurs is odd.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.tasks.khepera.arena import STICK_RADIUS, WHEEL_BASE
from shared.tasks.khepera.sensors import CAMERA_FOV_DEG, N_PIXELS

N_FEATURES = 7
N_STATES = 2**N_FEATURES
F_ALWAYS, F_STICK_VISIBLE, F_OBJECT_NEAR, F_STICK_NEAR, F_STUCK, F_HOLDING, F_GOAL = range(7)
FEATURE_NAMES = (
    "always",
    "stick_visible",
    "object_near",
    "stick_near",
    "stuck",
    "ball_grasped",
    "stick_hit",
)
FRONT_IR = slice(0, 6)
_BITS = (1 << np.arange(N_FEATURES)).astype(np.int64)


def stick_pixels_at(distance: float) -> int:
    """How many pixels the stick fills, seen head-on from ``distance`` metres (camera to axis)."""
    width = 2.0 * math.asin(min(STICK_RADIUS / max(distance, STICK_RADIUS), 1.0))
    return int(width / math.radians(CAMERA_FOV_DEG / N_PIXELS))


@dataclass(frozen=True)
class FeatureParams:
    """The thresholds that turn readings into the feature bits."""

    near_reading: float = 250.0
    """f3: IR reading (0..1023) above which an object is near, ~2.5 cm from the body."""
    dark_grey: float = 80.0
    """f2, f4: grey level (0..255) below which a pixel shows the stick."""
    near_stick_pixels: int = stick_pixels_at(0.08)
    """f4: dark pixels for 'stick near'; the default is the stick's width 8 cm away (15 px)."""
    stuck_window: int = 20
    """f5: window length in control steps (1 s at 20 Hz)."""
    stuck_distance: float = 0.005
    """f5: achieved wheel travel (m) over the window below which the robot is stuck."""
    stuck_min_command: float = 0.01
    """f5: commanded wheel travel (m) over the window needed for 'stuck' (not merely waiting)."""


def camera_features(pixels: np.ndarray, params: FeatureParams) -> tuple[bool, bool]:
    """(f2 stick in view, f4 stick near) from one line of grey levels."""
    dark = int(np.count_nonzero(pixels < params.dark_grey))
    return dark > 0, dark >= params.near_stick_pixels


def object_near(ir: np.ndarray, params: FeatureParams) -> bool:
    """f3 from the front IR readings."""
    return bool(ir[FRONT_IR].max() > params.near_reading)


def wheel_travel(before: tuple[float, float, float], after: tuple[float, float, float]) -> float:
    """Mean absolute travel of the two wheels (m) that a pose change implies.

    Forward motion and turning both count, so turning in place is not 'stuck'; sliding
    sideways (along a wall) does not, as the wheels cannot roll that way.
    """
    dx, dy = after[0] - before[0], after[1] - before[1]
    forward = dx * math.cos(before[2]) + dy * math.sin(before[2])
    turn = (after[2] - before[2] + math.pi) % (2.0 * math.pi) - math.pi
    half = turn * WHEEL_BASE / 2.0
    return (abs(forward - half) + abs(forward + half)) / 2.0


class StuckWindow:
    """f5, a time-window feature: commanded vs achieved wheel travel over the last steps."""

    def __init__(self, params: FeatureParams) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        n = self.params.stuck_window
        self._commanded = [0.0] * n
        self._achieved = [0.0] * n
        self._sums = [0.0, 0.0]  # running sums: O(1) per step, on the hot path
        self._filled = 0
        self._next = 0

    def push(self, commanded: float, achieved: float) -> bool:
        """Add one step's commanded and achieved wheel travel (m); returns f5."""
        k = self._next
        self._sums[0] += commanded - self._commanded[k]
        self._sums[1] += achieved - self._achieved[k]
        self._commanded[k], self._achieved[k] = commanded, achieved
        self._next = (k + 1) % len(self._commanded)
        if self._next == 0:  # once per window, drop the running sums' rounding drift
            self._sums = [math.fsum(self._commanded), math.fsum(self._achieved)]
        self._filled = min(self._filled + 1, len(self._commanded))
        return self.stuck

    @property
    def stuck(self) -> bool:
        p = self.params
        return (
            self._filled == len(self._commanded)
            and self._sums[0] >= p.stuck_min_command
            and self._sums[1] < p.stuck_distance
        )


def feature_vector(
    ir: np.ndarray,
    pixels: np.ndarray,
    stuck: bool,
    holding: bool,
    goal: bool,
    params: FeatureParams,
) -> np.ndarray:
    """The seven feature bits, bool [7], f1 first."""
    visible, near = camera_features(pixels, params)
    return np.array(
        [True, visible, object_near(ir, params), near, stuck, holding, goal], dtype=bool
    )


def state_index(features: np.ndarray) -> int:
    """The integer state of one feature vector: f_i in bit i - 1."""
    return int(state_indices(np.asarray(features).reshape(1, N_FEATURES))[0])


def state_indices(batch: np.ndarray) -> np.ndarray:
    """State numbers int64 [n] of a batch of feature vectors [n, 7] (bits or 0/1 floats)."""
    bits = np.asarray(batch, dtype=np.float64).reshape(-1, N_FEATURES) > 0.5
    return bits.astype(np.int64) @ _BITS


def features_of(index: int) -> np.ndarray:
    """The feature bits, bool [7], of a state number: the inverse of :func:`state_index`."""
    if not 0 <= index < N_STATES:
        raise ValueError(f"state index {index} outside [0, {N_STATES})")
    return (index & _BITS) > 0
