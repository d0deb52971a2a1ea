"""Every number of the tetherball world, in one frozen dataclass (metres, kilograms, seconds).

The paper (Parisi et al., "Reinforcement Learning vs Human Programming in Tetherball Robot
Games", IROS 2015) gives no dimensions; these are chosen so that two arms on pedestals can reach
the ball's orbit from either side of the pole and so that about three windings shorten the rope
until neither arm can reach it (which ends a match):

- a 1.5 m pole of 4 cm radius (one winding takes about 0.29 m of rope at a 60 degree swing);
- a 1.1 m rope tied to the top of the pole, and a 12 cm, 120 g ball on its end (hanging, the ball
  is at 0.4 m; orbiting 60 degrees out, at a radius of 0.95 m and a height of 0.95 m);
- the arms' bases 1.45 m from the pole on the x axis, on 0.7 m pedestals; each arm has a base
  yaw, a shoulder and an elbow pitch and a wrist pitch (4 DoF: the paper's BioRob has 6; ours
  keeps one per role: swing, reach, height, paddle angle), links of 0.45 and 0.40 m and a
  22 x 16 cm paddle, reaching from 0.4 m to 1.1 m from its shoulder;
- series-elastic joints like the BioRob's: a motor drives the link through a torsion spring, so
  the PD controller with gravity compensation tracks a desired trajectory with lag and
  overshoot that it does not model.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

N_JOINTS = 4
JOINT_NAMES = ("yaw", "shoulder", "elbow", "wrist")


@dataclasses.dataclass(frozen=True)
class TetherballParams:
    """The tetherball world. Player 0 stands at x = -base_distance and hits clockwise seen from
    above; player 1 stands at x = +base_distance and hits counter-clockwise."""

    # -- pole, rope and ball --
    pole_height: float = 1.5
    """Height of the pole's top, where the rope is tied."""
    pole_radius: float = 0.04
    """The rope winds around this radius."""
    rope_length: float = 1.1
    """From the tie to the ball's centre."""
    tie_azimuth: float = math.pi / 2
    """Where on the top's rim the rope is tied (radians about the pole; +y, away from both
    players)."""
    rope_stiffness: float = 2000.0
    """N/m: the rope stretches a little under tension (1.5 mm at 3 N) and never compresses."""
    rope_damping_ratio: float = 0.3
    """Damping of the rope's stretch, as a fraction of critical for the ball's mass."""
    ball_radius: float = 0.06
    ball_mass: float = 0.12
    ball_drag: float = 0.03
    """Linear velocity damping of the ball (air drag), per second."""
    ball_restitution: float = 0.6
    """Coefficient of restitution between the ball and a paddle."""
    # -- arms --
    base_distance: float = 1.45
    """Each arm's base from the pole's axis, along x."""
    pedestal_height: float = 0.7
    """The yaw joint's height (the top of the pedestal the arm stands on)."""
    shoulder_offset: float = 0.08
    """The shoulder's height above the yaw joint."""
    upper_arm: float = 0.45
    forearm: float = 0.40
    paddle_length: float = 0.22
    """Along the arm; the paddle's face is vertical, facing the swing."""
    paddle_height: float = 0.16
    link_masses: tuple[float, float, float, float] = (0.6, 0.8, 0.5, 0.2)
    """Yaw housing, upper arm, forearm, paddle: a light arm."""
    joint_lower: tuple[float, float, float, float] = (-1.8, -1.4, -0.2, -1.6)
    joint_upper: tuple[float, float, float, float] = (1.8, 1.2, 2.4, 1.6)
    rest_posture: tuple[float, float, float, float] = (0.0, -0.6, 1.9, -1.3)
    """The arm folded up and back, clear of the ball's orbit."""
    # -- series-elastic drive and the PD controller with gravity compensation --
    spring_stiffness: tuple[float, float, float, float] = (60.0, 90.0, 50.0, 15.0)
    """N m/rad between each motor and its link."""
    spring_damping: tuple[float, float, float, float] = (1.5, 2.0, 1.0, 0.1)
    """About a fifth of critical with the links' inertia: the link rings after a fast move."""
    motor_inertia: tuple[float, float, float, float] = (0.03, 0.04, 0.02, 0.004)
    """kg m^2, reflected through the gearing."""
    kp: tuple[float, float, float, float] = (120.0, 160.0, 90.0, 20.0)
    """PD gains on the motor angles (N m/rad), toward the desired link angle plus the spring
    wind-up that gravity needs there."""
    kd: tuple[float, float, float, float] = (6.0, 8.0, 4.0, 0.6)
    torque_limit: tuple[float, float, float, float] = (40.0, 60.0, 30.0, 8.0)
    # -- sensing (the paper: a ceiling Kinect at 30 Hz) --
    camera_rate: float = 30.0
    """Ball position measurements per second."""
    camera_noise: float = 0.01
    """Sd of each coordinate of a ball measurement (m)."""
    # -- simulation --
    time_step: float = 1.0 / 240.0
    """pybullet's step; the controllers run at this rate too."""

    def __post_init__(self) -> None:
        positive = (
            "pole_height",
            "pole_radius",
            "rope_length",
            "rope_stiffness",
            "ball_radius",
            "ball_mass",
            "base_distance",
            "pedestal_height",
            "upper_arm",
            "forearm",
            "paddle_length",
            "paddle_height",
            "camera_rate",
            "time_step",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"tetherball.{name} must be finite and > 0, got {value!r}")
        for name in ("rope_damping_ratio", "ball_drag", "camera_noise", "shoulder_offset"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"tetherball.{name} must be finite and >= 0, got {value!r}")
        if not 0.0 <= self.ball_restitution <= 1.0:
            raise ValueError(
                f"tetherball.ball_restitution must lie in [0, 1], got {self.ball_restitution}"
            )
        per_joint = (
            "link_masses",
            "joint_lower",
            "joint_upper",
            "rest_posture",
            "spring_stiffness",
            "spring_damping",
            "motor_inertia",
            "kp",
            "kd",
            "torque_limit",
        )
        for name in per_joint:
            value = getattr(self, name)
            if len(value) != N_JOINTS or not all(math.isfinite(v) for v in value):
                raise ValueError(
                    f"tetherball.{name} needs {N_JOINTS} finite numbers, got {value!r}"
                )
        for name in ("link_masses", "spring_stiffness", "motor_inertia", "torque_limit"):
            if min(getattr(self, name)) <= 0:
                raise ValueError(f"tetherball.{name} must all be > 0")
        for j in range(N_JOINTS):
            if not self.joint_lower[j] <= self.rest_posture[j] <= self.joint_upper[j]:
                raise ValueError(f"tetherball.rest_posture[{j}] outside the joint limits")
        if self.rope_length >= self.pole_height + self.pedestal_height:
            raise ValueError("tetherball.rope_length must leave the hanging ball off the ground")


def tetherball_params(
    overrides: TetherballParams | Mapping[str, Any] | None = None,
) -> TetherballParams:
    """The default world with ``overrides`` (a task argument ``world = {...}``) applied; unknown
    names are an error."""
    if overrides is None:
        return TetherballParams()
    if isinstance(overrides, TetherballParams):
        return overrides
    if not isinstance(overrides, Mapping):
        raise ValueError(
            f"world must be a table of parameters (TOML: world = {{kp = [...]}}), "
            f"not {type(overrides).__name__} {overrides!r}"
        )
    known = {f.name for f in dataclasses.fields(TetherballParams)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"unknown tetherball world parameters {unknown}; known: {sorted(known)}")
    values: dict[str, Any] = {
        k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()
    }
    return TetherballParams(**values)
