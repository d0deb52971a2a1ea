"""The Khepera's IR proximity sensors and linear camera: ray layout and reading models.

Section 3.1: eight IR sensors measure proximity 0-5 cm (six in front, two at the back); the
vision turret gives a linear image of 64 pixels and 256 grey levels over about 36 degrees,
designed for objects 5-50 cm away, with no tilt, so only things taller than 5 cm are seen. The
geometry (which ray meets what) is :meth:`.world.World.cast`; this module says where the rays go
and turns what they meet into noisy readings. Pure functions: noise comes from the caller's rng.
"""

from __future__ import annotations

import math

import numpy as np

IR_MAX = 1023
"""10-bit IR readings: 0 (nothing within range) .. 1023 (touching)."""
IR_BEARINGS_DEG = (80.0, 45.0, 10.0, -10.0, -45.0, -80.0, -160.0, 160.0)
"""Sensors 0-5 front, left to right; 6 back right, 7 back left (counter-clockwise positive)."""
N_IR = len(IR_BEARINGS_DEG)
IR_RANGE = 0.05
"""IR sees 0-5 cm from the body surface."""
IR_CONE_DEG = (-10.0, 0.0, 10.0)
"""Each IR sensor is three rays over its emission cone and reads the nearest, so a 3.5 cm ball
between two sensors' axes is not missed."""
N_IR_RAYS = N_IR * len(IR_CONE_DEG)

N_PIXELS = 64
CAMERA_FOV_DEG = 36.0
CAMERA_RANGE = 0.5
"""Designed for objects 5-50 cm away; a pixel whose ray meets nothing closer reads FAR_GREY.
(Nearer than 5 cm the stick still reads dark here: 'stick near' needs it.)"""
FAR, WALL, STICK = 0, 1, 2
"""What a pixel's ray meets."""
WALL_GREY, STICK_GREY, FAR_GREY = 220.0, 30.0, 140.0
"""White walls, the black stick, and a dim far wall beyond the camera's range."""
_GREY_OF = np.array([FAR_GREY, WALL_GREY, STICK_GREY])

_HALF_FOV = math.radians(CAMERA_FOV_DEG) / 2.0
PIXEL_BEARINGS = _HALF_FOV - (np.arange(N_PIXELS) + 0.5) * (2.0 * _HALF_FOV / N_PIXELS)
"""Bearing of each pixel's line of sight, radians counter-clockwise from the heading; pixel 0
is leftmost."""


def ray_layout(
    robot_radius: float, ir_z: float, camera_z: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every ray of a step in the body frame (x ahead, y left): the 24 IR rays sensor by
    sensor, then the 64 pixels. Returns start and end points [n, 2] and heights [n].

    An IR ray passes through its sensor's mount on the body surface but starts ``robot_radius``
    behind it, inside the body (rays do not see the robot, see ``world.RAY_MASK``): a ray that
    starts on a surface costs Bullet ~3x more. So a reading's distance is the hit distance less
    ``robot_radius``. Pixel rays start at the body axis, above the body.
    """
    mounts = np.repeat(np.radians(IR_BEARINGS_DEG), len(IR_CONE_DEG))
    ir_bearing = mounts + np.tile(np.radians(IR_CONE_DEG), N_IR)
    bearing = np.concatenate([ir_bearing, PIXEL_BEARINGS])
    is_ir = np.arange(len(bearing)) < N_IR_RAYS
    starts = np.zeros((len(bearing), 2))
    starts[is_ir, 0] = robot_radius * (np.cos(mounts) - np.cos(ir_bearing))
    starts[is_ir, 1] = robot_radius * (np.sin(mounts) - np.sin(ir_bearing))
    length = np.where(is_ir, robot_radius + IR_RANGE, CAMERA_RANGE)
    ends = starts + length[:, None] * np.column_stack([np.cos(bearing), np.sin(bearing)])
    return starts, ends, np.where(is_ir, ir_z, camera_z)


def ir_readings(distance: np.ndarray, noise: np.ndarray, noise_std: float) -> np.ndarray:
    """Readings [8] 0..1023 (integers as floats) from distances to the body surface [8] (inf:
    nothing in range) and standard normal draws [8]. The response falls off as
    (1 - d / range)^2, roughly the Khepera's curve: ~370 at 2 cm, ~40 at 4 cm."""
    closeness = np.maximum(1.0 - distance / IR_RANGE, 0.0)  # distance >= 0: at most 1
    reading = IR_MAX * closeness * closeness + noise_std * noise
    return np.rint(np.minimum(np.maximum(reading, 0.0), IR_MAX))


def grey_levels(seen: np.ndarray, noise: np.ndarray, noise_std: float) -> np.ndarray:
    """Grey levels [64] 0..255 (integers as floats) from what each pixel sees [64] (FAR, WALL,
    STICK) and standard normal draws [64]."""
    grey = _GREY_OF[seen] + noise_std * noise
    return np.rint(np.minimum(np.maximum(grey, 0.0), 255.0))
