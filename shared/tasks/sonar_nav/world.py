"""The pybullet scene of ``zenrl/SonarNav-v0``: room, obstacles, a person, sonar rays, bumps.

The robot is kinematic: pybullet does geometry only, never dynamics. Every obstacle and wall is a
vertical prism standing on the floor and the sonar ring is horizontal, so the world is in effect
2-D. That lets the round robot body be a *sphere* of the body's radius at the sonar height: its
distance to a vertical prism taller than the sphere equals the 2-D disc distance exactly, and
Bullet answers sphere-box queries in closed form. All static geometry is one compound body, so a
collision query is one ``getClosestPoints`` call and a sonar scan one ``rayTestBatch``.

The person is kinematic too: a cylinder walking back and forth at constant speed. Against the
round robot a collision is two circles overlapping, so the sweep tests it in closed form; pybullet
holds a copy of the person only so that the sonar sees it. The person walks through furniture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet
from pybullet_utils.bullet_client import BulletClient

ROBOT_RADIUS = 0.203
"""MagellanPro: 16 in (0.406 m) across (Section 2.1)."""
PERSON_RADIUS = 0.20
OBSTACLE_HEIGHT = 0.5
SONAR_Z = 0.25
"""Height of the sonar ring and of the body sphere: mid-height of every prism."""
WALL_THICKNESS = 0.1
MAX_SUBSTEP = 0.025
"""Collision sweep resolution, metres: a bump stops the robot within this of the contact."""
REBUILDS_PER_RESET = 200
"""Static-body rebuilds between full resets (bounds pybullet's shape leak, see set_layout)."""


@dataclass(frozen=True)
class Room:
    """The free floor between the walls' inner faces, metres in the start frame."""

    x_min: float = -0.6
    x_max: float = 1.8
    y_min: float = -1.8
    y_max: float = 0.6


@dataclass(frozen=True)
class BoxObstacle:
    """An upright box: centre, half-sides along its own axes, yaw (radians)."""

    x: float
    y: float
    half_x: float
    half_y: float
    yaw: float = 0.0

    def distance(self, px: float, py: float) -> float:
        """Floor distance from a point to the box (0 inside)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        lx, ly = c * (px - self.x) + s * (py - self.y), c * (py - self.y) - s * (px - self.x)
        return math.hypot(max(abs(lx) - self.half_x, 0.0), max(abs(ly) - self.half_y, 0.0))


@dataclass(frozen=True)
class CylinderObstacle:
    x: float
    y: float
    radius: float

    def distance(self, px: float, py: float) -> float:
        return max(math.hypot(px - self.x, py - self.y) - self.radius, 0.0)


@dataclass(frozen=True)
class Layout:
    """Everything static: the room's walls and the furniture inside it."""

    room: Room = field(default_factory=Room)
    boxes: tuple[BoxObstacle, ...] = ()
    cylinders: tuple[CylinderObstacle, ...] = ()


DEFAULT_GOAL = (1.0, -1.0)
"""Section 5: the goal at (1, -1) in the robot's start frame, 1.41 m ahead and to the right."""
LAYOUTS: dict[str, Layout] = {
    "paper": Layout(boxes=(BoxObstacle(0.75, -0.2, 0.15, 0.15),)),
    "blocked": Layout(
        boxes=(BoxObstacle(0.75, -0.2, 0.15, 0.15), BoxObstacle(0.5, -0.5, 0.15, 0.15))
    ),
    "empty": Layout(),
}
"""``paper``: one box beside the direct path; ``blocked``: plus a box on it; ``empty``: no box."""


def random_layout(
    rng: np.random.Generator, room: Room = Room(), attempts: int = 100
) -> tuple[Layout, tuple[float, float]]:
    """1-4 boxes (sides 0.2-0.4 m) and a goal 0.8-1.6 m from the start at any bearing.

    Goals stay 0.35 m inside the walls; boxes leave 0.35 m of free floor around the robot's body
    at the start and at the goal, room to turn away. Each draw gets ``attempts`` tries; if the
    goal never fits, or no box does, the paper's layout and goal are returned, so a reset ends.
    """
    margin = 0.35
    goal = None
    for _ in range(attempts):
        r, bearing = rng.uniform(0.8, 1.6), rng.uniform(-math.pi, math.pi)
        gx, gy = r * math.cos(bearing), r * math.sin(bearing)
        if room.x_min + margin <= gx <= room.x_max - margin and (
            room.y_min + margin <= gy <= room.y_max - margin
        ):
            goal = (gx, gy)
            break
    if goal is None:
        return LAYOUTS["paper"], DEFAULT_GOAL
    boxes = []
    for _ in range(int(rng.integers(1, 5))):
        for _ in range(attempts):
            hx, hy = rng.uniform(0.1, 0.2, size=2)
            box = BoxObstacle(
                float(rng.uniform(room.x_min, room.x_max)),
                float(rng.uniform(room.y_min, room.y_max)),
                float(hx),
                float(hy),
                float(rng.uniform(0.0, math.pi / 2)),
            )
            clearance = ROBOT_RADIUS + margin
            if box.distance(0.0, 0.0) >= clearance and box.distance(*goal) >= clearance:
                boxes.append(box)
                break
    if not boxes:
        return LAYOUTS["paper"], DEFAULT_GOAL
    return Layout(room=room, boxes=tuple(boxes)), goal


@dataclass(frozen=True)
class PersonPath:
    """A person pacing from ``a`` to ``b`` and back at ``speed`` m/s, ``phase`` seconds in."""

    a: tuple[float, float]
    b: tuple[float, float]
    speed: float
    phase: float

    def position(self, t: float) -> tuple[float, float]:
        length = math.dist(self.a, self.b)
        if length < 1e-9:
            return self.a
        s = (self.speed * (t + self.phase)) % (2.0 * length)
        u = (s if s <= length else 2.0 * length - s) / length
        return (self.a[0] + u * (self.b[0] - self.a[0]), self.a[1] + u * (self.b[1] - self.a[1]))


def crossing_segment(
    goal: tuple[float, float],
    room: Room = Room(),
    half_length: float = 1.0,
    start: tuple[float, float] = (0.0, 0.0),
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Where the person walks: across the start-goal line at its middle, at right angles.

    The crossing point is at least 0.45 m from the start, so the person never starts on the
    robot; each half is shortened (along the line, which keeps that distance) to stay a
    person's radius inside the walls.
    """
    gx, gy = goal[0] - start[0], goal[1] - start[1]
    distance = max(math.hypot(gx, gy), 1e-9)
    ux, uy = gx / distance, gy / distance
    along = max(0.45, 0.5 * distance)
    cx, cy = start[0] + along * ux, start[1] + along * uy
    lo = (room.x_min + PERSON_RADIUS, room.y_min + PERSON_RADIUS)
    hi = (room.x_max - PERSON_RADIUS, room.y_max - PERSON_RADIUS)
    ends = []
    for dx, dy in ((-uy, ux), (uy, -ux)):
        reach = half_length
        for c, d, low, high in ((cx, dx, lo[0], hi[0]), (cy, dy, lo[1], hi[1])):
            if d > 1e-12:
                reach = min(reach, (high - c) / d)
            elif d < -1e-12:
                reach = min(reach, (low - c) / d)
        reach = max(reach, 0.0)
        ends.append((cx + reach * dx, cy + reach * dy))
    return ends[0], ends[1]


@dataclass(frozen=True)
class Sweep:
    """How a move went: the fraction of it done, and where the bump was if there was one."""

    fraction: float
    contact_direction: float | None
    """World angle (radians) from the robot's centre toward the contact; None: no bump."""


class World:
    """One pybullet DIRECT client holding the static scene and the person's sonar image."""

    def __init__(self) -> None:
        self._bullet: BulletClient | None = BulletClient(connection_mode=pybullet.DIRECT)
        # The hot path calls pybullet with the client id directly: BulletClient wraps each call
        # in a fresh functools.partial, which costs more than some of the queries themselves.
        self._cid: int = self._bullet._client
        self._layout: Layout | None = None
        self._static_body = -1
        self._person_body = -1
        self._removed = 0
        self._robot_shape = pybullet.createCollisionShape(
            pybullet.GEOM_SPHERE, radius=ROBOT_RADIUS, physicsClientId=self._cid
        )

    def set_layout(self, layout: Layout) -> None:
        """Rebuild the static body, only if the layout changed."""
        if layout == self._layout:
            return
        cid = self._cid
        if self._static_body >= 0:
            # pybullet never frees a shape a removed body used (~17 kB each), and a full
            # resetSimulation costs ~1 ms: remove bodies, and reset once per REBUILDS_PER_RESET.
            self._removed += 1
            if self._removed < REBUILDS_PER_RESET:
                pybullet.removeBody(self._static_body, physicsClientId=cid)
            else:
                pybullet.resetSimulation(physicsClientId=cid)
                self._removed, self._person_body = 0, -1
                self._robot_shape = pybullet.createCollisionShape(
                    pybullet.GEOM_SPHERE, radius=ROBOT_RADIUS, physicsClientId=cid
                )
        room, h, t = layout.room, OBSTACLE_HEIGHT / 2.0, WALL_THICKNESS / 2.0
        cx, cy = (room.x_min + room.x_max) / 2.0, (room.y_min + room.y_max) / 2.0
        wx, wy = (room.x_max - room.x_min) / 2.0 + 2 * t, (room.y_max - room.y_min) / 2.0 + 2 * t
        parts = [  # (type, half extents, radius, position, yaw): four walls, then the furniture
            (pybullet.GEOM_BOX, (t, wy, h), 0.0, (room.x_min - t, cy), 0.0),
            (pybullet.GEOM_BOX, (t, wy, h), 0.0, (room.x_max + t, cy), 0.0),
            (pybullet.GEOM_BOX, (wx, t, h), 0.0, (cx, room.y_min - t), 0.0),
            (pybullet.GEOM_BOX, (wx, t, h), 0.0, (cx, room.y_max + t), 0.0),
        ]
        parts += [
            (pybullet.GEOM_BOX, (b.half_x, b.half_y, h), 0.0, (b.x, b.y), b.yaw)
            for b in layout.boxes
        ]
        parts += [
            (pybullet.GEOM_CYLINDER, (0.0, 0.0, 0.0), c.radius, (c.x, c.y), 0.0)
            for c in layout.cylinders
        ]
        shape = pybullet.createCollisionShapeArray(
            shapeTypes=[p[0] for p in parts],
            halfExtents=[p[1] for p in parts],
            radii=[p[2] for p in parts],
            lengths=[OBSTACLE_HEIGHT] * len(parts),
            collisionFramePositions=[(p[3][0], p[3][1], h) for p in parts],
            collisionFrameOrientations=[
                (0.0, 0.0, math.sin(p[4] / 2), math.cos(p[4] / 2)) for p in parts
            ],
            physicsClientId=cid,
        )
        self._static_body = pybullet.createMultiBody(
            baseMass=0.0, baseCollisionShapeIndex=shape, physicsClientId=cid
        )
        self._layout = layout

    def set_person(self, x: float, y: float) -> None:
        """Place the person's sonar image, creating it on first use."""
        cid = self._cid
        if self._person_body < 0:
            shape = pybullet.createCollisionShape(
                pybullet.GEOM_CYLINDER,
                radius=PERSON_RADIUS,
                height=OBSTACLE_HEIGHT,
                physicsClientId=cid,
            )
            self._person_body = pybullet.createMultiBody(
                baseMass=0.0, baseCollisionShapeIndex=shape, physicsClientId=cid
            )
        pybullet.resetBasePositionAndOrientation(
            self._person_body,
            (x, y, OBSTACLE_HEIGHT / 2.0),
            (0.0, 0.0, 0.0, 1.0),
            physicsClientId=cid,
        )

    def _closest(self, x: float, y: float, within: float) -> tuple[float, float]:
        """Body clearance to the static scene (inf beyond ``within``) and the direction to it."""
        points = pybullet.getClosestPoints(
            bodyA=-1,
            bodyB=self._static_body,
            distance=within,
            collisionShapeA=self._robot_shape,
            collisionShapePositionA=(x, y, SONAR_Z),
            physicsClientId=self._cid,
        )
        if not points:
            return math.inf, 0.0
        nearest = min(points, key=lambda p: p[8])
        normal = nearest[7]  # on the obstacle, pointing toward the robot
        return nearest[8], math.atan2(-normal[1], -normal[0])

    def sweep(
        self,
        x: float,
        y: float,
        heading: float,
        distance: float,
        person: PersonPath | None = None,
        t0: float = 0.0,
        duration: float = 1.0,
    ) -> Sweep:
        """Move the body ``distance`` along ``heading`` from (x, y) until it would touch anything.

        Substep k of n (n so that each is at most MAX_SUBSTEP) is tested at world time
        t0 + duration * k / n against the person; k = 0 is the pose after the turn in place. The
        static scene is tested only where the body could reach it: one clearance query at the
        start says how far the move is certainly free, which for most moves is all of it.
        """
        n = max(1, math.ceil(distance / MAX_SUBSTEP))
        c, s = math.cos(heading), math.sin(heading)
        free, _ = self._closest(x, y, distance + 1e-6)
        touching = ROBOT_RADIUS + PERSON_RADIUS
        for k in range(n + 1):
            step = distance * k / n
            px, py = x + step * c, y + step * s
            if step >= free:
                clearance, direction = self._closest(px, py, 0.0)
                if clearance < 0.0:
                    return Sweep(max(k - 1, 0) / n, direction)
            if person is not None:
                qx, qy = person.position(t0 + duration * k / n)
                if math.hypot(qx - px, qy - py) < touching:
                    return Sweep(max(k - 1, 0) / n, math.atan2(qy - py, qx - px))
        return Sweep(1.0, None)

    def cast_rays(
        self, origins: np.ndarray, angles: np.ndarray, max_range: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Cast horizontal rays from floor points [n, 2] along world ``angles`` [n].

        Returns each ray's hit distance (inf when nothing lies within ``max_range``) and the
        cosine of its incidence angle to the hit surface (1 = head-on).
        """
        directions = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
        starts = np.column_stack([origins, np.full(len(origins), SONAR_Z)])
        ends = starts.copy()
        ends[:, :2] += max_range * directions
        hits = pybullet.rayTestBatch(starts, ends, physicsClientId=self._cid)
        # (body, fraction, normal x, normal y) per ray: body -1 means no hit.
        table = np.array([(h[0], h[2], h[4][0], h[4][1]) for h in hits], dtype=np.float64)
        found = table[:, 0] >= 0.0
        distance = np.where(found, table[:, 1] * max_range, np.inf)
        cos_incidence = -np.einsum("ij,ij->i", directions, table[:, 2:])
        return distance, np.where(found, cos_incidence, 1.0)

    def close(self) -> None:
        """Disconnect the client; calling it again does nothing."""
        if self._bullet is not None:
            self._bullet.disconnect()
            self._bullet = None
