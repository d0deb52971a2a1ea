"""The five modules of Table 2: local controllers and their operating conditions.

A module is the paper's M^(i) = (Z^(i), delta^(i)) (Section 2.2): a controller with an internal
state (here the phase of a manoeuvre) that maps the robot's sensors to wheel speeds and gripper
events at every control step, and a condition on the features under which it may be chosen
(:func:`admissible`). Modules are numbered by the feature that enables them: module k is
action k - 1. ``busy`` says the module is inside a manoeuvre that must not be cut short; the
env does not end a decision then (the paper switched observation off while Module 3 ran).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from shared.tasks.khepera.arena import MAX_WHEEL_SPEED, WHEEL_BASE
from shared.tasks.khepera.features import (
    F_HOLDING,
    F_OBJECT_NEAR,
    F_STICK_NEAR,
    F_STICK_VISIBLE,
    F_STUCK,
    FRONT_IR,
)
from shared.tasks.khepera.sensors import IR_BEARINGS_DEG, IR_MAX, PIXEL_BEARINGS

N_MODULES = 5
EXPLORE, GO_TO_STICK, EXAMINE_GRASP, HIT_STICK, GO_BACKWARD = range(N_MODULES)
MODULE_NAMES = ("explore", "go_to_stick", "examine_grasp", "hit_stick", "go_backward")
FRONT_BEARINGS = np.radians(IR_BEARINGS_DEG[FRONT_IR])
BACK_IR = slice(6, 8)
CENTRE_IR = (2, 3)
"""The front sensors at +10 and -10 degrees."""
IR_FLOOR = 50.0
"""IR readings below this are taken for noise (5 sd of the env's default IR noise)."""
MAX_TURN_RATE = 2.0 * MAX_WHEEL_SPEED / WHEEL_BASE
"""rad/s: the wheels at full speed in opposite directions."""
MAX_REVERSE = 0.3
"""Explore backs off from a close obstacle at most at this fraction of cruise speed."""


def admissible(features: np.ndarray) -> np.ndarray:
    """Which modules may run, bool [..., 5], from feature bits [..., 7] (Table 2).

    1 always; 2 iff the stick is in view; 3 iff an object is near and no ball is held
    (grasping needs an empty gripper); 4 iff the stick is near; 5 iff the robot is stuck.
    """
    f = np.asarray(features) > 0.5
    return np.stack(
        [
            np.ones(f.shape[:-1], dtype=bool),
            f[..., F_STICK_VISIBLE],
            f[..., F_OBJECT_NEAR] & ~f[..., F_HOLDING],
            f[..., F_STICK_NEAR],
            f[..., F_STUCK],
        ],
        axis=-1,
    )


class Grip(enum.IntEnum):
    NONE = 0
    GRASP = 1  # close the fingers on whatever is between them
    RELEASE = 2  # open them: a held ball leaves at the kick speed


@dataclass(frozen=True)
class Sensors:
    """What the controllers see at one control step."""

    ir: np.ndarray  # [8] readings 0..1023, sensors as world.IR_BEARINGS_DEG
    pixels: np.ndarray  # [64] grey levels 0..255, pixel 0 leftmost
    holding: bool  # the object-presence sensor


@dataclass(frozen=True)
class Command:
    left: float  # wheel speeds, m/s
    right: float
    grip: Grip = Grip.NONE


def wheels(v: float, omega: float, grip: Grip = Grip.NONE) -> Command:
    """Wheel speeds for forward speed ``v`` (m/s) and turn rate ``omega`` (rad/s, ccw)."""
    half = omega * WHEEL_BASE / 2.0
    return Command(v - half, v + half, grip)


@dataclass(frozen=True)
class ModuleParams:
    """The controllers' gains and timings; steps are control steps (``control_dt`` s)."""

    control_dt: float = 0.05
    cruise_speed: float = 0.06
    """Forward speed (m/s) of exploring and going to the stick; reversing uses it too."""
    avoid_gain: float = 8.0
    """Explore: turn rate (rad/s) per unit of lateral IR proximity, away from the obstacle."""
    wander_rate: float = 1.0
    """Explore: std (rad/s) of a random turn, correlated over ``wander_time`` s, so the robot
    covers the arena instead of circling."""
    wander_time: float = 1.5
    brake: float = 2.0
    """Explore: forward speed falls by this fraction of cruise per unit of front proximity
    (reading / 1023), to reversing at MAX_REVERSE of cruise."""
    head_on: float = 0.3
    """Explore: front proximity above which, with the sides balanced within
    ``head_on_balance``, the robot spins in place (one way per decision)."""
    head_on_balance: float = 0.15
    stick_gain: float = 3.0
    """Go to the stick: turn rate (rad/s) per radian of the stick's bearing in the image."""
    dark_grey: float = 80.0
    """Go to the stick: pixels below this grey level show the stick."""
    approach_speed: float = 0.02
    """Examine: creeping speed toward the object."""
    face_gain: float = 3.0
    """Examine: turn rate (rad/s) per radian of the object's IR bearing."""
    face_deg: float = 4.0
    """Examine: the object is faced when its IR bearing is within this of the heading."""
    contact_reading: float = 700.0
    """Examine: a centre IR reading above this means touching (about 1 cm)."""
    max_turn_steps: int = 20
    max_approach_steps: int = 30
    gripper_steps: int = 5
    """Steps to lower the arm, and again to close or open the fingers."""
    backoff_steps: int = 10
    """Examine: steps of reversing away from an object that is no ball (1.5 cm)."""
    turn_away_deg: float = 120.0
    """Examine: how far the robot then turns away from it."""
    spin_rate: float = 0.5 * MAX_TURN_RATE
    """Turn rate (rad/s) of turns in place: turning away, unjamming, a head-on obstacle."""
    backward_steps: int = 15
    """Go backward: steps of the reversing manoeuvre (4.5 cm at cruise speed)."""
    veer_rate: float = 1.0
    """Go backward: turn rate (rad/s) while reversing, one way per decision."""
    kick_speed: float = 0.15
    """Hit the stick: speed (m/s) at which the ball jumps out of the opened gripper."""


def facing_error(ir: np.ndarray) -> float:
    """How far (rad, counter-clockwise) to turn to face the nearest object by IR: the bearing
    of the strongest front sensor until that is one of the two centre ones (+-10 deg), then
    their imbalance, which is 0 when the object is dead ahead. (A mean of all bearings would
    aim between two balls, or between a ball and the wall behind it.)"""
    front = ir[FRONT_IR]
    k = int(np.argmax(front))
    if front[k] < IR_FLOOR:  # nothing there (any more): hold still
        return 0.0
    if k not in CENTRE_IR:
        return float(FRONT_BEARINGS[k])
    left, right = float(front[CENTRE_IR[0]]), float(front[CENTRE_IR[1]])
    return float(FRONT_BEARINGS[CENTRE_IR[0]]) * (left - right) / max(left + right, 1.0)


class Explore:
    """Module 1: Braitenberg-style wandering, forward when clear, turning away from obstacles."""

    busy = False

    def __init__(self, params: ModuleParams) -> None:
        self.p = params
        self._wander = 0.0
        self._spin = 1.0

    def start(self, rng: np.random.Generator) -> None:
        self._wander = float(rng.normal(0.0, self.p.wander_rate))
        self._spin = 1.0 if rng.random() < 0.5 else -1.0

    def step(self, sensors: Sensors, rng: np.random.Generator) -> Command:
        p, dt = self.p, self.p.control_dt
        # Ornstein-Uhlenbeck wander: std wander_rate, correlation time wander_time.
        decay = dt / p.wander_time
        self._wander += -decay * self._wander + p.wander_rate * math.sqrt(2 * decay) * float(
            rng.standard_normal()
        )
        proximity = sensors.ir[FRONT_IR] / IR_MAX
        side = float(proximity @ np.sin(FRONT_BEARINGS))  # > 0: obstacles on the left
        ahead = float(proximity[1:5].max())  # the four sensors within 45 deg of the heading
        omega = -p.avoid_gain * side + self._wander
        if ahead > p.head_on and abs(side) < p.head_on_balance:  # no side to prefer: spin
            omega = self._spin * p.spin_rate
        v = p.cruise_speed * min(max(1.0 - p.brake * ahead, -MAX_REVERSE), 1.0)
        return wheels(v, omega)


class GoToStick:
    """Module 2: a proportional controller turning toward the stick's place in the image."""

    busy = False

    def __init__(self, params: ModuleParams) -> None:
        self.p = params

    def start(self, rng: np.random.Generator) -> None:
        pass

    def step(self, sensors: Sensors, rng: np.random.Generator) -> Command:
        dark = sensors.pixels < self.p.dark_grey
        if not dark.any():
            return wheels(self.p.cruise_speed, 0.0)
        bearing = float(PIXEL_BEARINGS[dark].mean())
        return wheels(self.p.cruise_speed, self.p.stick_gain * bearing)


class ExamineGrasp:
    """Module 3: face the nearest object by IR, creep up to it, lower the arm, close the
    fingers. A ball is then held; anything else the robot backs away from, turns from by
    ``turn_away_deg`` and leaves, straight on, until a feature changes. (Without the turn it
    would face the same wall again when the next decision chose this module again.)"""

    TURN, APPROACH, LOWER, CLOSE, BACKOFF, TURN_AWAY, LEAVE, DONE = range(8)

    def __init__(self, params: ModuleParams) -> None:
        self.p = params
        self.phase, self._steps, self._away = self.DONE, 0, 1.0

    @property
    def busy(self) -> bool:
        return self.phase < self.LEAVE

    def start(self, rng: np.random.Generator) -> None:
        self.phase, self._steps = self.TURN, 0

    def _next(self, phase: int) -> None:
        self.phase, self._steps = phase, 0

    def step(self, sensors: Sensors, rng: np.random.Generator) -> Command:
        p = self.p
        self._steps += 1
        error = facing_error(sensors.ir)
        if self.phase == self.TURN:
            if abs(error) <= math.radians(p.face_deg) or self._steps > p.max_turn_steps:
                self._next(self.APPROACH)
            else:
                return wheels(0.0, p.face_gain * error)
        if self.phase == self.APPROACH:
            touching = sensors.ir[list(CENTRE_IR)].max() >= p.contact_reading
            if touching or self._steps > p.max_approach_steps:
                self._next(self.LOWER)
            else:
                return wheels(p.approach_speed, p.face_gain * error)
        if self.phase == self.LOWER:
            if self._steps >= p.gripper_steps:
                self._next(self.CLOSE)
            return wheels(0.0, 0.0)
        if self.phase == self.CLOSE:
            if self._steps >= p.gripper_steps:
                self._next(self.BACKOFF)  # the env grasps now; see below if it held
                self._away = -1.0 if error >= 0.0 else 1.0
                return wheels(0.0, 0.0, Grip.GRASP)
            return wheels(0.0, 0.0)
        if sensors.holding:
            self.phase = self.DONE
            return wheels(0.0, 0.0)
        if self.phase == self.BACKOFF:
            if self._steps >= p.backoff_steps:
                self._next(self.TURN_AWAY)
            return wheels(-p.cruise_speed / 2.0, 0.0)
        if self.phase == self.TURN_AWAY:
            if self._steps * p.spin_rate * p.control_dt >= math.radians(p.turn_away_deg):
                self._next(self.LEAVE)
            return wheels(0.0, self._away * p.spin_rate)
        return wheels(p.cruise_speed, 0.0)


class HitStick:
    """Module 4: lower the arm and open the fingers, so a held ball jumps out ahead."""

    LOWER, OPEN, DONE = range(3)

    def __init__(self, params: ModuleParams) -> None:
        self.p = params
        self.phase, self._steps = self.DONE, 0

    @property
    def busy(self) -> bool:
        return self.phase != self.DONE

    def start(self, rng: np.random.Generator) -> None:
        self.phase, self._steps = self.LOWER, 0

    def step(self, sensors: Sensors, rng: np.random.Generator) -> Command:
        self._steps += 1
        if self.phase == self.LOWER and self._steps >= self.p.gripper_steps:
            self.phase, self._steps = self.OPEN, 0
        elif self.phase == self.OPEN and self._steps >= self.p.gripper_steps:
            self.phase = self.DONE
            return wheels(0.0, 0.0, Grip.RELEASE)
        # Done: the gripper is open and the robot waits; without a ball nothing changes.
        return wheels(0.0, 0.0)


class GoBackward:
    """Module 5: reverse out of a stuck position, veering a little; stop reversing when the
    back IR sensors touch something and turn in place instead."""

    def __init__(self, params: ModuleParams) -> None:
        self.p = params
        self._steps, self._veer = params.backward_steps, 1.0

    @property
    def busy(self) -> bool:
        return self._steps < self.p.backward_steps

    def start(self, rng: np.random.Generator) -> None:
        self._steps = 0
        self._veer = 1.0 if rng.random() < 0.5 else -1.0

    def step(self, sensors: Sensors, rng: np.random.Generator) -> Command:
        self._steps += 1
        blocked = sensors.ir[BACK_IR].max() >= self.p.contact_reading
        if blocked or not self.busy:
            return wheels(0.0, self._veer * self.p.spin_rate)
        return wheels(-self.p.cruise_speed, self._veer * self.p.veer_rate)


class Module(Protocol):
    """What the env needs of a module's controller."""

    @property
    def busy(self) -> bool: ...

    def start(self, rng: np.random.Generator) -> None: ...

    def step(self, sensors: Sensors, rng: np.random.Generator) -> Command: ...


def make_modules(params: ModuleParams) -> tuple[Module, ...]:
    """One controller per module, in Table 2's order (module k at index k - 1)."""
    return (
        Explore(params),
        GoToStick(params),
        ExamineGrasp(params),
        HitStick(params),
        GoBackward(params),
    )
