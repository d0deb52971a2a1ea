"""The arena's geometry (Section 3.1) and the random layout of each trial.

A 50 x 50 cm arena with white walls, a black stick 7 cm tall in the (-x, -y) corner, three white
balls 3.5 cm across and a Khepera (55 mm across, two wheels 52 mm apart). The walls and the stick
are given as triangle meshes: Bullet tests a ray against a triangle in closed form but against a
convex shape (box, cylinder) by an iterative cast, ~1 us a ray (see :mod:`.world`).
"""

from __future__ import annotations

import math

import numpy as np

ARENA_HALF = 0.25
"""The free floor spans -0.25..0.25 m in x and y."""
WALL_HEIGHT = 0.10
"""Taller than the camera's 5 cm horizon: the camera sees the walls."""
STICK_XY = (-0.23, -0.23)
STICK_RADIUS = 0.006
STICK_HEIGHT = 0.07
STICK_SIDES = 24
BALL_RADIUS = 0.0175
BALL_MASS = 0.005
ROBOT_RADIUS = 0.0275
ROBOT_HEIGHT = 0.03
ROBOT_MASS = 0.08
WHEEL_BASE = 0.052
MAX_WHEEL_SPEED = 0.1
"""m/s per wheel; commands beyond it are clipped."""
IR_Z = BALL_RADIUS
"""IR height: the balls' equator."""
CAMERA_Z = 0.06
"""The camera looks horizontally above 5 cm: walls and stick, never a ball (3.5 cm)."""


Mesh = tuple[tuple[tuple[float, float, float], ...], tuple[int, ...]]
"""Vertices and triangle indices, world coordinates."""


def wall_mesh() -> Mesh:
    """The walls' four inner faces."""
    a, z = ARENA_HALF, WALL_HEIGHT
    corners = [(-a, -a), (a, -a), (a, a), (-a, a)]
    vertices = [(x, y, 0.0) for x, y in corners] + [(x, y, z) for x, y in corners]
    indices: list[int] = []
    for i in range(4):
        j = (i + 1) % 4
        indices += [i, j, j + 4, i, j + 4, i + 4]
    return tuple(vertices), tuple(indices)


def stick_mesh() -> Mesh:
    """The stick: a closed prism of STICK_SIDES sides standing at STICK_XY."""
    k, (cx, cy) = STICK_SIDES, STICK_XY
    angles = [2.0 * math.pi * i / k for i in range(k)]
    ring = [(cx + STICK_RADIUS * math.cos(a), cy + STICK_RADIUS * math.sin(a)) for a in angles]
    vertices = [(x, y, z) for z in (0.0, STICK_HEIGHT) for x, y in ring]
    vertices.append((cx, cy, STICK_HEIGHT))
    indices: list[int] = []
    for i in range(k):
        j = (i + 1) % k
        indices += [i, j, j + k, i, j + k, i + k, i + k, j + k, 2 * k]  # two sides, one of the top
    return tuple(vertices), tuple(indices)


def random_layout(
    rng: np.random.Generator, n_balls: int, attempts: int = 200
) -> tuple[tuple[float, float, float], np.ndarray]:
    """A robot pose (x, y, heading) and ball centres [n_balls, 2], drawn clear of each other.

    The robot stands >= 1 cm clear of the walls and >= 10 cm from the stick; balls lie >= 5 mm
    from the walls, >= 8 cm from the stick, >= 3 cm clear of the robot and of each other.
    Rejection sampling, ``attempts`` tries per item; an item that never fits takes a fixed
    spot, so a reset always ends.
    """
    lo = -ARENA_HALF + ROBOT_RADIUS + 0.01
    robot = (0.1, 0.1)
    for _ in range(attempts):
        x, y = rng.uniform(lo, -lo, size=2)
        if math.dist((x, y), STICK_XY) >= 0.10:
            robot = (float(x), float(y))
            break
    heading = float(rng.uniform(-math.pi, math.pi))
    balls: list[tuple[float, float]] = []
    lo = -ARENA_HALF + BALL_RADIUS + 0.005
    for i in range(n_balls):
        spot = (0.2 - 0.05 * i, -0.2 + 0.05 * i)
        for _ in range(attempts):
            x, y = rng.uniform(lo, -lo, size=2)
            if (
                math.dist((x, y), STICK_XY) >= 0.08
                and math.dist((x, y), robot) >= ROBOT_RADIUS + BALL_RADIUS + 0.03
                and all(math.dist((x, y), b) >= 2 * BALL_RADIUS + 0.03 for b in balls)
            ):
                spot = (float(x), float(y))
                break
        balls.append(spot)
    return (robot[0], robot[1], heading), np.array(balls, dtype=np.float64).reshape(-1, 2)
