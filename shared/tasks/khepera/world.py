"""The pybullet world of ``zenrl/KheperaForaging-v0``: physics, rays and the gripper.

The geometry is :mod:`.arena`'s; where the sensors' rays go and how what they meet becomes a
reading is :mod:`.sensors`'.

The robot is a dynamic cylinder driven by setting its base velocity from the wheel speeds at
every control step; it has no friction with anything (the wheels' grip is the velocity we set)
and a huge roll and pitch inertia, so it stays upright and pushes the balls, which are dynamic
spheres with rolling friction that bounce off the walls. A tilted floor is a tilted gravity
vector: the same pull on the balls, while floor, walls and rays stay axis-aligned.

All IR and camera rays of a control step go into one ``rayTestBatch``, which is most of a step's
cost. Bullet tests a ray against a triangle in closed form but against a convex shape by an
iterative cast, ~1 us a ray: so the walls are their four inner faces and the stick a 24-sided
prism, static triangle meshes (a cylinder stick made facing it 4x dearer). A held ball is lifted
out of the scene: collision group 0, so neither bodies nor rays meet it, carried above the robot.

Each reset rebuilds the scene after ``resetSimulation``, which frees every shape (removed bodies
would leave theirs behind) and clears Bullet's contact caches, so a seed gives the same trial
whatever ran before; it takes ~3 ms, ~1% of a trial.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet
from pybullet_utils.bullet_client import BulletClient

from shared.tasks.khepera.arena import (
    ARENA_HALF,
    BALL_MASS,
    BALL_RADIUS,
    CAMERA_Z,
    IR_Z,
    MAX_WHEEL_SPEED,
    ROBOT_HEIGHT,
    ROBOT_MASS,
    ROBOT_RADIUS,
    STICK_RADIUS,
    STICK_XY,
    WHEEL_BASE,
    stick_mesh,
    wall_mesh,
)
from shared.tasks.khepera.sensors import (
    FAR,
    IR_CONE_DEG,
    IR_RANGE,
    N_IR,
    N_IR_RAYS,
    STICK,
    WALL,
    ray_layout,
)

CARRY_Z = ROBOT_HEIGHT + BALL_RADIUS
"""A held ball sits in the raised gripper above the body."""
GRASP_REACH = 0.015
"""A ball is between the fingers when its centre lies 0..(ball radius + this) beyond the
body's front and within GRASP_HALF_WIDTH of the heading line."""
GRASP_HALF_WIDTH = 0.015
RELEASE_GAP = 0.002
"""A released ball is put down this far clear of the body's front."""

ROBOT_GROUP = 4
"""The robot's collision group: it collides with everything, but rays leave it out (their
mask lacks this bit): Bullet may report a ray starting inside a moved body as hitting it."""
RAY_MASK = -1 ^ ROBOT_GROUP
BALL_GROUP, BALL_MASK = 1, -1
"""pybullet's defaults for a dynamic body, restored when a held ball is let go."""
GRAVITY = 9.81
DOWNHILL = (-1.0 / math.sqrt(2.0), -1.0 / math.sqrt(2.0))
"""Downhill direction of a tilted floor: toward the stick's corner."""


class World:
    """One pybullet DIRECT client holding the arena, the robot and the balls."""

    def __init__(
        self,
        tilt_deg: float = 0.0,
        control_dt: float = 0.05,
        physics_substeps: int = 3,
        rolling_friction: float = 3e-4,
        ball_restitution: float = 0.6,
    ) -> None:
        self._bullet: BulletClient | None = BulletClient(connection_mode=pybullet.DIRECT)
        # The hot path calls pybullet with the client id directly: BulletClient wraps each call
        # in a fresh functools.partial, which costs more than some of the queries themselves.
        self._cid: int = self._bullet._client
        self.tilt_deg, self.control_dt = float(tilt_deg), float(control_dt)
        self.physics_substeps = int(physics_substeps)
        self.rolling_friction, self.ball_restitution = rolling_friction, ball_restitution
        starts, ends, heights = ray_layout(ROBOT_RADIUS, IR_Z, CAMERA_Z)
        self._n_rays = len(heights)
        self._body_points = np.vstack([starts, ends])  # [2n, 2]: all starts, then all ends
        self._rays = np.empty((2 * self._n_rays, 3))  # the same in the world, with heights
        self._rays[:, 2] = np.concatenate([heights, heights])
        # pybullet keeps a reference to every object passed to createCollisionShape's vertices
        # and to createMultiBody's basePosition items: pass the same ones at every reset (new
        # ones would leak ~9 kB a reset) and place the bodies afterwards.
        self._wall_mesh, self._stick_mesh = wall_mesh(), stick_mesh()
        self._robot = self._walls = self._stick = -1
        self._balls: list[int] = []
        self.held: int | None = None  # index of the ball in the gripper
        self.pose = (0.0, 0.0, 0.0)

    # -- scene -----------------------------------------------------------------------------------
    def reset(self, robot_pose: tuple[float, float, float], ball_xy: np.ndarray) -> None:
        """Rebuild the scene with the robot and the balls at rest where given."""
        cid = self._cid
        pybullet.resetSimulation(physicsClientId=cid)
        pybullet.setPhysicsEngineParameter(
            fixedTimeStep=self.control_dt,
            numSubSteps=self.physics_substeps,
            numSolverIterations=10,
            restitutionVelocityThreshold=0.01,  # slow balls bounce too (default 0.2 m/s)
            physicsClientId=cid,
        )
        tilt = math.radians(self.tilt_deg)
        pull = GRAVITY * math.sin(tilt)
        pybullet.setGravity(
            pull * DOWNHILL[0], pull * DOWNHILL[1], -GRAVITY * math.cos(tilt), physicsClientId=cid
        )
        self._build_arena()
        self._balls = [self._add_ball(float(x), float(y)) for x, y in np.reshape(ball_xy, (-1, 2))]
        x, y, heading = (float(v) for v in robot_pose)
        self._robot = self._add_robot(x, y, heading)
        self.held = None
        self.pose = (x, y, heading)

    def _build_arena(self) -> None:
        cid = self._cid
        floor = pybullet.createCollisionShape(pybullet.GEOM_PLANE, physicsClientId=cid)
        floor = pybullet.createMultiBody(0.0, floor, physicsClientId=cid)
        pybullet.changeDynamics(floor, -1, lateralFriction=0.5, physicsClientId=cid)
        meshes = []
        for vertices, indices in (self._wall_mesh, self._stick_mesh):
            shape = pybullet.createCollisionShape(
                pybullet.GEOM_MESH, vertices=vertices, indices=indices, physicsClientId=cid
            )
            meshes.append(pybullet.createMultiBody(0.0, shape, physicsClientId=cid))
            pybullet.changeDynamics(
                meshes[-1], -1, lateralFriction=0.5, restitution=0.8, physicsClientId=cid
            )
        self._walls, self._stick = meshes

    def _add_ball(self, x: float, y: float) -> int:
        cid = self._cid
        shape = pybullet.createCollisionShape(
            pybullet.GEOM_SPHERE, radius=BALL_RADIUS, physicsClientId=cid
        )
        ball = pybullet.createMultiBody(BALL_MASS, shape, physicsClientId=cid)
        pybullet.resetBasePositionAndOrientation(
            ball, (x, y, BALL_RADIUS), (0.0, 0.0, 0.0, 1.0), physicsClientId=cid
        )
        pybullet.changeDynamics(
            ball,
            -1,
            lateralFriction=0.5,
            rollingFriction=self.rolling_friction,
            spinningFriction=self.rolling_friction,
            restitution=self.ball_restitution,
            # A ball at rest sleeps (any contact wakes it): balls pressed into the corner by a
            # tilted floor would otherwise cost ~4x the physics of the rest of the scene.
            activationState=pybullet.ACTIVATION_STATE_ENABLE_SLEEPING,
            physicsClientId=cid,
        )
        return ball

    def _add_robot(self, x: float, y: float, heading: float) -> int:
        cid = self._cid
        shape = pybullet.createCollisionShape(
            pybullet.GEOM_CYLINDER, radius=ROBOT_RADIUS, height=ROBOT_HEIGHT, physicsClientId=cid
        )
        robot = pybullet.createMultiBody(ROBOT_MASS, shape, physicsClientId=cid)
        pybullet.resetBasePositionAndOrientation(
            robot,
            (x, y, ROBOT_HEIGHT / 2.0),
            (0.0, 0.0, math.sin(heading / 2.0), math.cos(heading / 2.0)),
            physicsClientId=cid,
        )
        pybullet.setCollisionFilterGroupMask(robot, -1, ROBOT_GROUP, -1, physicsClientId=cid)
        pybullet.changeDynamics(
            robot,
            -1,
            lateralFriction=0.0,  # the wheels' grip is the velocity drive() sets
            restitution=0.0,
            linearDamping=0.0,
            angularDamping=0.0,
            localInertiaDiagonal=(1e3, 1e3, ROBOT_MASS * ROBOT_RADIUS**2 / 2.0),  # upright
            physicsClientId=cid,
        )
        return robot

    # -- motion ----------------------------------------------------------------------------------
    def drive(self, left: float, right: float) -> tuple[float, float, float]:
        """Run one control step at these wheel speeds (m/s); returns the new pose."""
        cid = self._cid
        left = min(max(left, -MAX_WHEEL_SPEED), MAX_WHEEL_SPEED)
        right = min(max(right, -MAX_WHEEL_SPEED), MAX_WHEEL_SPEED)
        v, omega = (left + right) / 2.0, (right - left) / WHEEL_BASE
        heading = self.pose[2]
        pybullet.resetBaseVelocity(
            self._robot,
            (v * math.cos(heading), v * math.sin(heading), 0.0),
            (0.0, 0.0, omega),
            physicsClientId=cid,
        )
        pybullet.stepSimulation(physicsClientId=cid)
        (x, y, _), q = pybullet.getBasePositionAndOrientation(self._robot, physicsClientId=cid)
        # Roll and pitch stay ~0 (huge inertia), so the yaw is the quaternion's z rotation.
        self.pose = (x, y, 2.0 * math.atan2(q[2], q[3]))
        if self.held is not None:
            self._carry(self._balls[self.held])
        return self.pose

    def _carry(self, ball: int) -> None:
        pybullet.resetBasePositionAndOrientation(
            ball,
            (self.pose[0], self.pose[1], CARRY_Z),
            (0.0, 0.0, 0.0, 1.0),
            physicsClientId=self._cid,
        )
        pybullet.resetBaseVelocity(
            ball, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=self._cid
        )

    # -- sensing ---------------------------------------------------------------------------------
    def cast(self) -> tuple[np.ndarray, np.ndarray]:
        """All rays of one step: IR distances [8] from the body surface (inf: nothing within
        range) and what each pixel's ray meets [64] (sensors.FAR, WALL or STICK)."""
        x, y, heading = self.pose
        c, s = math.cos(heading), math.sin(heading)
        n, rays = self._n_rays, self._rays
        np.matmul(self._body_points, np.array([[c, s], [-s, c]]), out=rays[:, :2])
        rays[:, 0] += x
        rays[:, 1] += y
        hits = pybullet.rayTestBatch(
            rays[:n], rays[n:], collisionFilterMask=RAY_MASK, physicsClientId=self._cid
        )
        body_ids, _, fractions, _, _ = zip(*hits, strict=True)
        body, fraction = np.array(body_ids), np.array(fractions)
        reach = fraction[:N_IR_RAYS] * (ROBOT_RADIUS + IR_RANGE) - ROBOT_RADIUS
        ir = np.where(body[:N_IR_RAYS] >= 0, np.maximum(reach, 0.0), np.inf)
        seen = body[N_IR_RAYS:]
        pixels = np.where(seen == self._stick, STICK, np.where(seen >= 0, WALL, FAR))
        return ir.reshape(N_IR, len(IR_CONE_DEG)).min(axis=1), pixels

    # -- gripper ---------------------------------------------------------------------------------
    def ball_positions(self) -> np.ndarray:
        """Ball centres [n, 3], held ones included (above the robot)."""
        return np.array(
            [
                pybullet.getBasePositionAndOrientation(b, physicsClientId=self._cid)[0]
                for b in self._balls
            ],
            dtype=np.float64,
        ).reshape(-1, 3)

    def grasp(self) -> bool:
        """Close the fingers: the ball nearest the front between them is held, if any."""
        if self.held is not None:
            return True
        x, y, heading = self.pose
        c, s = math.cos(heading), math.sin(heading)
        best, best_ahead = None, math.inf
        for i, (bx, by, bz) in enumerate(self.ball_positions()):
            ahead = c * (bx - x) + s * (by - y) - ROBOT_RADIUS
            across = -s * (bx - x) + c * (by - y)
            reachable = 0.0 <= ahead <= BALL_RADIUS + GRASP_REACH and bz < 2 * BALL_RADIUS
            if reachable and abs(across) <= GRASP_HALF_WIDTH and ahead < best_ahead:
                best, best_ahead = i, ahead
        if best is None:
            return False
        self.held = best
        pybullet.setCollisionFilterGroupMask(self._balls[best], -1, 0, 0, physicsClientId=self._cid)
        self._carry(self._balls[best])
        return True

    def release(self, speed: float) -> tuple[float, float] | None:
        """Open the fingers: a held ball is put down in front and rolls off at ``speed``.

        Returns where the ball left the gripper (before being kept inside the arena and off the
        stick), or None when no ball was held.
        """
        if self.held is None:
            return None
        cid, ball = self._cid, self._balls[self.held]
        x, y, heading = self.pose
        c, s = math.cos(heading), math.sin(heading)
        reach = ROBOT_RADIUS + BALL_RADIUS + RELEASE_GAP
        out = (x + reach * c, y + reach * s)
        limit = ARENA_HALF - BALL_RADIUS
        bx, by = min(max(out[0], -limit), limit), min(max(out[1], -limit), limit)
        gap = math.dist((bx, by), STICK_XY)
        clear = STICK_RADIUS + BALL_RADIUS + RELEASE_GAP
        if gap < clear:  # put it down touching the stick, not inside it
            ux, uy = (bx - STICK_XY[0], by - STICK_XY[1]) if gap > 1e-9 else (c, s)
            norm = math.hypot(ux, uy)
            bx, by = STICK_XY[0] + clear * ux / norm, STICK_XY[1] + clear * uy / norm
        pybullet.setCollisionFilterGroupMask(ball, -1, BALL_GROUP, BALL_MASK, physicsClientId=cid)
        pybullet.resetBasePositionAndOrientation(
            ball, (bx, by, BALL_RADIUS), (0.0, 0.0, 0.0, 1.0), physicsClientId=cid
        )
        spin = speed / BALL_RADIUS  # rolling without slipping: spin about the left axis
        pybullet.resetBaseVelocity(
            ball, (speed * c, speed * s, 0.0), (-spin * s, spin * c, 0.0), physicsClientId=cid
        )
        pybullet.changeDynamics(
            ball, -1, activationState=pybullet.ACTIVATION_STATE_WAKE_UP, physicsClientId=cid
        )
        self.held = None
        return out

    def close(self) -> None:
        """Disconnect the client; calling it again does nothing."""
        if self._bullet is not None:
            self._bullet.disconnect()
            self._bullet = None
