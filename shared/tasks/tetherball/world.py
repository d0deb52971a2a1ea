"""The tetherball world in pybullet (DIRECT mode): the pole, the ball on its rope, two arms.

:class:`TetherballWorld` owns one pybullet client. Each :meth:`TetherballWorld.step` applies the
rope's pull (:mod:`.rope`), runs each arm's series-elastic drive one step and steps the physics.
The arms are pybullet multibodies whose joints pybullet only ever receives torques for: the
motor, the torsion spring between motor and link and the PD controller with gravity
compensation live here, in numpy, so the controllers' desired trajectories are followed with
the lag and overshoot of a cable-driven arm (the paper's BioRob), which neither player models.

Nothing here is random; the camera's noise is drawn by the env from its seeded generator.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pybullet

from shared.tasks.tetherball.params import N_JOINTS, TetherballParams
from shared.tasks.tetherball.rope import RopeState, advance_rope, rope_force, unwound_rope

HIT_DIRECTION = (-1.0, 1.0)  # player 0 winds clockwise (angular momentum about z < 0)


@dataclasses.dataclass
class ArmDrive:
    """One arm's motors: their angles and speeds (the springs' other ends)."""

    motor: np.ndarray  # [N_JOINTS]
    motor_velocity: np.ndarray


@dataclasses.dataclass(frozen=True)
class Contact:
    player: int
    part: str  # "paddle", "arm" or "pedestal"


def base_position(world: TetherballParams, player: int) -> np.ndarray:
    """The arm's yaw joint: on the x axis at -base_distance (player 0) or +base_distance."""
    side = -1.0 if player == 0 else 1.0
    return np.array([side * world.base_distance, 0.0, world.pedestal_height])


def base_yaw(player: int) -> float:
    """The heading of an arm at zero yaw: facing the pole."""
    return 0.0 if player == 0 else math.pi


def arm_points(world: TetherballParams, player: int, q: np.ndarray) -> np.ndarray:
    """Shoulder, elbow, wrist and paddle centre [4, 3] in the world for joint angles ``q`` [4]
    (the analytical player's kinematic model; the same geometry pybullet builds)."""
    yaw = base_yaw(player) + q[0]
    heading = np.array([math.cos(yaw), math.sin(yaw)])
    shoulder = base_position(world, player) + np.array([0.0, 0.0, world.shoulder_offset])
    points, reach, drop, pitch = [shoulder], 0.0, 0.0, 0.0
    # Pitch about the arm's horizontal axis: positive pitch lowers the link (x toward -z).
    for length, joint in (
        (world.upper_arm, q[1]),
        (world.forearm, q[2]),
        (0.5 * world.paddle_length, q[3]),
    ):
        pitch += joint
        reach += length * math.cos(pitch)
        drop += length * math.sin(pitch)
        points.append(shoulder + np.array([reach * heading[0], reach * heading[1], -drop]))
    return np.array(points)


def forward_kinematics(world: TetherballParams, player: int, q: np.ndarray) -> np.ndarray:
    """The paddle's centre [3] in the world for joint angles ``q`` [4]."""
    return arm_points(world, player, q)[-1]


class TetherballWorld:
    """The physics of one tetherball court. Not thread-safe; one pybullet client each."""

    def __init__(self, world: TetherballParams) -> None:
        self.world = world
        self.client = pybullet.connect(pybullet.DIRECT)
        try:
            self._build()
        except Exception:
            pybullet.disconnect(self.client)
            raise
        self.rope = unwound_rope(world)
        self.drives = [ArmDrive(np.zeros(N_JOINTS), np.zeros(N_JOINTS)) for _ in range(2)]

    # -- building ------------------------------------------------------------------------------
    def _build(self) -> None:
        w, c = self.world, self.client
        pybullet.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
        pybullet.setTimeStep(w.time_step, physicsClientId=c)
        ground = pybullet.createCollisionShape(pybullet.GEOM_PLANE, physicsClientId=c)
        self.ground = pybullet.createMultiBody(0.0, ground, physicsClientId=c)
        pole = pybullet.createCollisionShape(
            pybullet.GEOM_CYLINDER, radius=w.pole_radius, height=w.pole_height, physicsClientId=c
        )
        self.pole = pybullet.createMultiBody(
            0.0, pole, basePosition=[0, 0, w.pole_height / 2], physicsClientId=c
        )
        ball = pybullet.createCollisionShape(
            pybullet.GEOM_SPHERE, radius=w.ball_radius, physicsClientId=c
        )
        self.ball = pybullet.createMultiBody(
            w.ball_mass, ball, basePosition=self.hanging_ball(), physicsClientId=c
        )
        pybullet.changeDynamics(
            self.ball,
            -1,
            linearDamping=0.0,
            angularDamping=0.05,
            restitution=w.ball_restitution,
            lateralFriction=0.3,
            physicsClientId=c,
        )
        self.arms = [self._build_arm(player) for player in (0, 1)]
        self.pedestals = [self._build_pedestal(player) for player in (0, 1)]
        for arm, pedestal in zip(self.arms, self.pedestals, strict=True):
            for link in range(-1, N_JOINTS):
                pybullet.setCollisionFilterPair(arm, self.ground, link, -1, 0, physicsClientId=c)
            # The yaw housing sits on its pedestal; only the moving links can strike it.
            pybullet.setCollisionFilterPair(arm, pedestal, 0, -1, 0, physicsClientId=c)

    def _build_pedestal(self, player: int) -> int:
        w, c = self.world, self.client
        half = [0.08, 0.08, w.pedestal_height / 2 - 0.02]
        shape = pybullet.createCollisionShape(
            pybullet.GEOM_BOX, halfExtents=half, physicsClientId=c
        )
        position = base_position(self.world, player) * np.array([1.0, 1.0, 0.0])
        position[2] = half[2]
        return pybullet.createMultiBody(
            0.0, shape, basePosition=position.tolist(), physicsClientId=c
        )

    def _build_arm(self, player: int) -> int:
        w, c = self.world, self.client
        cap = pybullet.GEOM_CAPSULE

        def capsule(length: float, radius: float) -> int:
            # Along the link's x axis from its joint: a capsule's axis is z, so turn it.
            return pybullet.createCollisionShape(
                cap,
                radius=radius,
                height=max(1e-3, length - 2 * radius),
                collisionFramePosition=[length / 2, 0, 0],
                collisionFrameOrientation=pybullet.getQuaternionFromEuler([0, math.pi / 2, 0]),
                physicsClientId=c,
            )

        housing = pybullet.createCollisionShape(
            pybullet.GEOM_SPHERE, radius=0.06, physicsClientId=c
        )
        paddle = pybullet.createCollisionShape(
            pybullet.GEOM_BOX,
            halfExtents=[w.paddle_length / 2, 0.012, w.paddle_height / 2],
            collisionFramePosition=[w.paddle_length / 2, 0, 0],
            physicsClientId=c,
        )
        shapes = [housing, capsule(w.upper_arm, 0.03), capsule(w.forearm, 0.025), paddle]
        lengths = (0.0, w.upper_arm, w.forearm, w.paddle_length)
        positions = [[0, 0, 0], [0, 0, w.shoulder_offset], [w.upper_arm, 0, 0], [w.forearm, 0, 0]]
        axes = [[0, 0, 1], [0, 1, 0], [0, 1, 0], [0, 1, 0]]
        body = pybullet.createMultiBody(
            0.0,
            -1,
            basePosition=base_position(w, player).tolist(),
            baseOrientation=pybullet.getQuaternionFromEuler([0, 0, base_yaw(player)]),
            linkMasses=list(w.link_masses),
            linkCollisionShapeIndices=shapes,
            linkVisualShapeIndices=[-1] * N_JOINTS,
            linkPositions=positions,
            linkOrientations=[[0, 0, 0, 1]] * N_JOINTS,
            linkInertialFramePositions=[[length / 2, 0, 0] for length in lengths],
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * N_JOINTS,
            linkParentIndices=[0, 1, 2, 3],
            linkJointTypes=[pybullet.JOINT_REVOLUTE] * N_JOINTS,
            linkJointAxis=axes,
            physicsClientId=c,
        )
        for j in range(N_JOINTS):
            # pybullet's default velocity motors would hold the joints: free them for torques.
            pybullet.setJointMotorControl2(
                body, j, pybullet.VELOCITY_CONTROL, force=0.0, physicsClientId=c
            )
            pybullet.changeDynamics(
                body,
                j,
                linearDamping=0.0,
                angularDamping=0.0,
                jointDamping=0.02,
                restitution=w.ball_restitution,
                lateralFriction=0.5,
                physicsClientId=c,
            )
        return body

    def close(self) -> None:
        if self.client is not None:
            pybullet.disconnect(self.client)
            self.client = None  # type: ignore[assignment]

    # -- rewinding -----------------------------------------------------------------------------
    def save_physics(self) -> int:
        """pybullet's state of every body, kept in the client until :meth:`restore_physics`."""
        return int(pybullet.saveState(physicsClientId=self.client))

    def restore_physics(self, state: int) -> None:
        """Back to a :meth:`save_physics` state, which is then freed (restore once)."""
        pybullet.restoreState(stateId=state, physicsClientId=self.client)
        pybullet.removeState(state, physicsClientId=self.client)

    # -- state ---------------------------------------------------------------------------------
    def hanging_ball(self) -> list[float]:
        w = self.world
        return [
            3 * w.pole_radius * math.cos(w.tie_azimuth),
            3 * w.pole_radius * math.sin(w.tie_azimuth),
            w.pole_height - w.rope_length,
        ]

    def ball_state(self) -> tuple[np.ndarray, np.ndarray]:
        position, _ = pybullet.getBasePositionAndOrientation(self.ball, physicsClientId=self.client)
        velocity, _ = pybullet.getBaseVelocity(self.ball, physicsClientId=self.client)
        return np.array(position), np.array(velocity)

    def set_ball(self, position: np.ndarray, velocity: np.ndarray, rope: RopeState) -> None:
        pybullet.resetBasePositionAndOrientation(
            self.ball, list(position), [0, 0, 0, 1], physicsClientId=self.client
        )
        pybullet.resetBaseVelocity(
            self.ball, list(velocity), [0, 0, 0], physicsClientId=self.client
        )
        self.rope = rope

    def joint_state(self, player: int) -> tuple[np.ndarray, np.ndarray]:
        states = pybullet.getJointStates(
            self.arms[player], range(N_JOINTS), physicsClientId=self.client
        )
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def set_arm(self, player: int, q: np.ndarray) -> None:
        """Put an arm at rest at ``q``, its motors where the springs hold it against gravity."""
        for j in range(N_JOINTS):
            pybullet.resetJointState(
                self.arms[player], j, float(q[j]), 0.0, physicsClientId=self.client
            )
        gravity = self.gravity_torques(player, q)
        stiffness = np.asarray(self.world.spring_stiffness)
        self.drives[player] = ArmDrive(
            np.asarray(q, float) + gravity / stiffness, np.zeros(N_JOINTS)
        )

    def gravity_torques(self, player: int, q: np.ndarray) -> np.ndarray:
        zeros = [0.0] * N_JOINTS
        torques = pybullet.calculateInverseDynamics(
            self.arms[player], [float(v) for v in q], zeros, zeros, physicsClientId=self.client
        )
        return np.asarray(torques, float)

    def paddle_centre(self, player: int) -> np.ndarray:
        state = pybullet.getLinkState(self.arms[player], N_JOINTS - 1, physicsClientId=self.client)
        return np.array(state[0])  # the inertial frame: the paddle's centre

    # -- stepping ------------------------------------------------------------------------------
    def step(self, desired: list[tuple[np.ndarray, np.ndarray] | None]) -> list[Contact]:
        """One physics step. ``desired[player]`` is that arm's (q_des, qd_des), or None to hold
        its motors where they are. Returns the ball's contacts with the arms and pedestals."""
        w, c = self.world, self.client
        position, velocity = self.ball_state()
        self.rope = advance_rope(w, self.rope, position)
        force = rope_force(w, self.rope, position, velocity) - w.ball_drag * w.ball_mass * velocity
        pybullet.applyExternalForce(
            self.ball,
            -1,
            force.tolist(),
            position.tolist(),
            pybullet.WORLD_FRAME,
            physicsClientId=c,
        )
        for player in (0, 1):
            self._drive(player, desired[player])
        pybullet.stepSimulation(physicsClientId=c)
        return self._contacts()

    def _drive(self, player: int, desired: tuple[np.ndarray, np.ndarray] | None) -> None:
        """The PD controller with gravity compensation runs on the motors: it drives each motor
        to the desired link angle plus the spring's wind-up that holds the link against gravity
        there. Only the spring's torque reaches the link, so the link follows the motor as a
        lightly damped mass on a spring: late and overshooting on a fast stroke."""
        w, drive = self.world, self.drives[player]
        q, qd = self.joint_state(player)
        stiffness = np.asarray(w.spring_stiffness)
        spring = stiffness * (drive.motor - q) + np.asarray(w.spring_damping) * (
            drive.motor_velocity - qd
        )
        if desired is not None:
            q_des, qd_des = desired
            gravity = self.gravity_torques(player, q_des)
            # Feed gravity forward and wind the spring up by what gravity needs at q_des: the
            # arm then comes to rest exactly at q_des.
            command = (
                np.asarray(w.kp) * (q_des + gravity / stiffness - drive.motor)
                + np.asarray(w.kd) * (qd_des - drive.motor_velocity)
                + gravity
            )
            limit = np.asarray(w.torque_limit)
            command = np.clip(command, -limit, limit)
            # The motor (reflected inertia J) turns under the command against the spring.
            accel = (command - spring) / np.asarray(w.motor_inertia)
            drive.motor_velocity = drive.motor_velocity + accel * w.time_step
            drive.motor = drive.motor + drive.motor_velocity * w.time_step
        else:  # hold: the motors stay where they are
            drive.motor_velocity = np.zeros(N_JOINTS)
        pybullet.setJointMotorControlArray(
            self.arms[player],
            list(range(N_JOINTS)),
            pybullet.TORQUE_CONTROL,
            forces=spring.tolist(),
            physicsClientId=self.client,
        )

    def _contacts(self) -> list[Contact]:
        out = []
        for player in (0, 1):
            for point in pybullet.getContactPoints(
                self.ball, self.arms[player], physicsClientId=self.client
            ):
                part = "paddle" if point[4] == N_JOINTS - 1 else "arm"
                out.append(Contact(player, part))
            if pybullet.getContactPoints(
                self.ball, self.pedestals[player], physicsClientId=self.client
            ):
                out.append(Contact(player, "pedestal"))
        return out

    def arm_hits_pedestal(self, player: int) -> bool:
        return bool(
            pybullet.getContactPoints(
                self.arms[player], self.pedestals[player], physicsClientId=self.client
            )
        )


def angular_momentum_sign(position: np.ndarray, velocity: np.ndarray) -> float:
    """The ball's sense of rotation about the pole: > 0 counter-clockwise seen from above."""
    return float(position[0] * velocity[1] - position[1] * velocity[0])


def goes_players_way(position: np.ndarray, velocity: np.ndarray, player: int) -> bool:
    """Whether the ball goes round the pole the way ``player`` hits it (winds it)."""
    return angular_momentum_sign(position, velocity) * HIT_DIRECTION[player] > 0
