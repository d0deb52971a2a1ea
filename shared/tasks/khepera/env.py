"""``zenrl/KheperaForaging-v0``: the module-level foraging task of "Modular RL: a case study".

The env is a thin stateful shell: physics and sensors live in :mod:`.world`, the feature bits
and their encoding in :mod:`.features`, the five controllers in :mod:`.modules`. One env step is
one *decision* of the module-level clock (Section 2.2): the chosen module runs at the sensor rate
until the feature vector changes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from shared.tasks.khepera.arena import BALL_RADIUS, STICK_RADIUS, STICK_XY, random_layout
from shared.tasks.khepera.features import (
    F_STICK_NEAR,
    F_STUCK,
    N_FEATURES,
    FeatureParams,
    StuckWindow,
    feature_vector,
    state_index,
    wheel_travel,
)
from shared.tasks.khepera.modules import (
    EXPLORE,
    HIT_STICK,
    N_MODULES,
    Grip,
    ModuleParams,
    Sensors,
    admissible,
    make_modules,
)
from shared.tasks.khepera.sensors import N_IR, grey_levels, ir_readings
from shared.tasks.khepera.world import World

ENV_ID = "zenrl/KheperaForaging-v0"
MAX_EPISODE_STEPS = 150
"""Decisions per trial (Section 3.3: "the number of decisions exceeded 150")."""
GAMMA = 0.99
JAM_REWARD = -float(round(1.0 / (1.0 - GAMMA)))
"""Section 3.3: a jam costs as much as never reaching the goal, 1 / (1 - gamma) = 100."""


class KheperaForagingEnv(gym.Env[np.ndarray, np.int64]):
    """Find a ball, carry it to the stick and hit the stick with it, by switching modules.

    ## Description
    The robot task of Section 3 of "Modular Reinforcement Learning: A Case Study in a Robot
    Domain": a Khepera-like robot (55 mm, two wheels 52 mm apart, <= 0.1 m/s) in a 50 x 50 cm
    arena with white walls, a black stick 7 cm tall in the (-x, -y) corner and three white balls
    of 3.5 cm that roll when pushed. It senses with 8 IR proximity sensors (0-5 cm, 10 bit), a
    64-pixel linear camera (36 deg, sees only what is taller than 5 cm: walls and stick, never a
    ball) and its gripper's object-presence sensor. pybullet does the physics (:mod:`.world`).
    The agent does not steer: it switches between the five modules of Table 2 (:mod:`.modules`).

    ## Action Space
    ``Discrete(5)``: action k runs module k + 1 of Table 2 (``MODULE_NAMES``): 0 explore while
    avoiding obstacles, 1 go to the stick, 2 examine the near object and grasp it if it is a
    ball, 3 hit the stick (lower the arm, open the fingers), 4 go backward. The module runs at
    the sensor rate (``control_dt``) until the feature vector changes - the module-level clock
    ticks only then - or for at most ``max_decision_steps`` sensor steps, when the decision
    ends anyway (``info["capped"]``). Modules 3, 4 and 5 finish their manoeuvre first
    (``busy``): a change during it counts only if it still holds at the end (the paper switched
    observation off while Module 3 ran). An inadmissible module runs module 1 instead, with
    ``info["fallback"] = True``; learners should choose among ``info["admissible"]``.

    ## Observation Space
    ``Box(0, 1, (7,), float32)``, the feature bits f1..f7 of Table 2 as 0.0/1.0 (see
    :mod:`.features`): always, stick in view, object near, stick near, stuck, ball grasped,
    stick hit with the ball. ``info["state_index"]`` is their integer code in ``[0, 128)`` (f_i
    in bit i - 1) and ``info["admissible"]`` the bool [5] mask of modules that may run.

    ## Rewards
    Negative costs (Section 3.3): -1 per decision, 0 for the decision that reaches the goal,
    ``JAM_REWARD`` = -100 for a jam.

    ## Starting State
    Robot pose and ball positions uniform over the arena, clear of each other, the walls and
    the stick (:func:`.arena.random_layout`), all drawn from ``np_random``; gripper empty.
    ``reset(options={"robot": (x, y, heading_rad), "balls": [(x, y), ...]})`` places either
    instead (the layout is still drawn, so the random stream stays the same).

    ## Episode End
    Terminated on the goal, f7 (``info["outcome"] == "goal"``): module 4 opens the gripper
    while the stick is near (f4) and the ball leaves it within ``hit_distance`` of the stick's
    surface. (The paper read f7 off the gripper; a ball that slips out is no goal here.)
    Terminated as ``"jammed"`` when the robot has been stuck (f5) for ``jam_steps`` sensor
    steps in a row. Truncated after ``MAX_EPISODE_STEPS`` = 150 decisions by the
    registration's time limit; the env counts decisions and labels that one ``"timeout"``
    (others ``"running"``).

    ``info`` also holds ``decisions``, ``module`` (0-based, after any fallback), ``fallback``,
    ``capped``, ``sensor_steps`` (this decision), ``sensor_steps_total``, ``balls_near_stick``
    (free balls within ``near_stick_radius`` of the stick's axis), ``robot_pose`` (x, y,
    heading) and ``ball_positions`` [n, 3].

    ## Arguments
    ``n_balls`` (3); ``tilt_deg`` (0): the floor slopes down toward the stick's corner,
    gathering the balls there (the paper's arena was "not completely level"); ``slip_prob``
    (0.002): chance per sensor step that a held ball slips out; ``control_dt`` (0.05 s: 20 Hz
    sensing and control) and ``physics_substeps`` (3); ``max_decision_steps`` (600 = 30 s);
    ``jam_steps`` (50, Section 3.3); ``hit_distance`` (0.03 m); ``near_stick_radius``
    (0.12 m); ``ir_noise`` (10, reading units) and ``camera_noise`` (5, grey levels);
    ``features`` (:class:`.features.FeatureParams`, or a dict of its fields) and ``modules``
    (:class:`.modules.ModuleParams`, likewise) for the thresholds and the controllers' gains.

    ## Version History
    * v0: initial version, after Sections 2.2 and 3.1-3.3 and Table 2 of the paper.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        n_balls: int = 3,
        tilt_deg: float = 0.0,
        slip_prob: float = 0.002,
        control_dt: float = 0.05,
        physics_substeps: int = 3,
        max_decision_steps: int = 600,
        jam_steps: int = 50,
        hit_distance: float = 0.03,
        near_stick_radius: float = 0.12,
        ir_noise: float = 10.0,
        camera_noise: float = 5.0,
        features: FeatureParams | Mapping[str, Any] | None = None,
        modules: ModuleParams | Mapping[str, Any] | None = None,
        render_mode: str | None = None,
    ) -> None:
        if n_balls < 1 or control_dt <= 0.0 or physics_substeps < 1 or max_decision_steps < 1:
            raise ValueError("n_balls, physics_substeps, max_decision_steps >= 1, control_dt > 0")
        if not 0.0 <= slip_prob <= 1.0:
            raise ValueError(f"slip_prob must lie in [0, 1], got {slip_prob}")
        self.render_mode = render_mode
        self.n_balls, self.slip_prob = int(n_balls), float(slip_prob)
        self.max_decision_steps, self.jam_steps = int(max_decision_steps), int(jam_steps)
        self.hit_distance, self.near_stick_radius = float(hit_distance), float(near_stick_radius)
        self.ir_noise, self.camera_noise = float(ir_noise), float(camera_noise)
        if not isinstance(features, FeatureParams):
            features = FeatureParams(**(features or {}))  # a TOML table's keys, say
        if not isinstance(modules, ModuleParams):
            modules = ModuleParams(**(modules or {}))
        self.feature_params = features
        # The controllers' clock is the env's, and they see the stick as f2 does.
        self.module_params = dataclasses.replace(
            modules, control_dt=float(control_dt), dark_grey=features.dark_grey
        )
        self.action_space = spaces.Discrete(N_MODULES)
        self.observation_space = spaces.Box(0.0, 1.0, (N_FEATURES,), dtype=np.float32)

        self._world = World(tilt_deg, control_dt, physics_substeps)
        self._modules = make_modules(self.module_params)
        self._stuck = StuckWindow(self.feature_params)
        self._features = np.zeros(N_FEATURES, dtype=bool)
        self._sensors: Sensors | None = None
        self._goal = False
        self._stuck_steps = 0
        self._decisions = 0
        self._sensor_steps_total = 0

    # -- the gymnasium contract ------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        pose, balls = random_layout(self.np_random, self.n_balls)
        if options is not None and "robot" in options:  # a placed scene, for tests and demos
            x, y, heading = (float(v) for v in options["robot"])
            pose = (x, y, heading)
        if options is not None and "balls" in options:
            balls = np.asarray(options["balls"], dtype=np.float64).reshape(-1, 2)
        self._world.reset(pose, balls)
        self._stuck.reset()
        self._goal = False
        self._stuck_steps = self._decisions = self._sensor_steps_total = 0
        self._sense()
        return self._obs(), self._info("running", EXPLORE, False, False, 0)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        index = int(action)
        if not 0 <= index < N_MODULES:
            raise ValueError(f"action {action!r} outside Discrete({N_MODULES})")
        fallback = not bool(admissible(self._features)[index])
        if fallback:
            index = EXPLORE
        module, rng = self._modules[index], self.np_random
        module.start(rng)
        start = self._features.copy()
        steps, jammed, capped = 0, False, True
        while steps < self.max_decision_steps:
            assert self._sensors is not None
            command = module.step(self._sensors, rng)
            if command.grip == Grip.GRASP:
                self._world.grasp()
            elif command.grip == Grip.RELEASE:
                self._release_by(index)
            before = self._world.pose
            after = self._world.drive(command.left, command.right)
            if self._world.held is not None and rng.random() < self.slip_prob:
                self._world.release(0.0)
            dt = self.module_params.control_dt
            commanded = (abs(command.left) + abs(command.right)) / 2.0 * dt
            self._stuck.push(commanded, wheel_travel(before, after))
            self._sense()
            steps += 1
            self._stuck_steps = self._stuck_steps + 1 if self._features[F_STUCK] else 0
            if self._goal:
                capped = False
                break
            if self._stuck_steps >= self.jam_steps:
                jammed, capped = True, False
                break
            if not module.busy and not np.array_equal(self._features, start):
                capped = False
                break
        self._decisions += 1
        self._sensor_steps_total += steps
        if self._goal:
            reward, terminated, outcome = 0.0, True, "goal"
        elif jammed:
            reward, terminated, outcome = JAM_REWARD, True, "jammed"
        else:
            reward, terminated = -1.0, False
            outcome = "timeout" if self._decisions >= MAX_EPISODE_STEPS else "running"
        return (
            self._obs(),
            reward,
            terminated,
            False,
            self._info(outcome, index, fallback, capped, steps),
        )

    def close(self) -> None:
        self._world.close()

    # -- internals -------------------------------------------------------------------------------
    def _release_by(self, module: int) -> None:
        """Open the gripper; the goal if the hit module does it with the stick near and the
        ball leaves within ``hit_distance`` of the stick's surface."""
        stick_near = bool(self._features[F_STICK_NEAR])
        out = self._world.release(self.module_params.kick_speed)
        if out is None or module != HIT_STICK or not stick_near:
            return
        gap = math.dist(out, STICK_XY) - STICK_RADIUS - BALL_RADIUS
        self._goal = gap <= self.hit_distance

    def _sense(self) -> None:
        distance, seen = self._world.cast()
        noise = self.np_random.standard_normal(N_IR + len(seen))
        ir = ir_readings(distance, noise[:N_IR], self.ir_noise)
        pixels = grey_levels(seen, noise[N_IR:], self.camera_noise)
        holding = self._world.held is not None
        self._sensors = Sensors(ir, pixels, holding)
        self._features = feature_vector(
            ir, pixels, self._stuck.stuck, holding, self._goal, self.feature_params
        )

    def _obs(self) -> np.ndarray:
        return self._features.astype(np.float32)

    def _balls_near_stick(self, balls: np.ndarray) -> int:
        free = [i for i in range(len(balls)) if i != self._world.held]
        gaps = np.hypot(balls[free, 0] - STICK_XY[0], balls[free, 1] - STICK_XY[1])
        return int(np.count_nonzero(gaps <= self.near_stick_radius))

    def _info(
        self, outcome: str, module: int, fallback: bool, capped: bool, steps: int
    ) -> dict[str, Any]:
        balls = self._world.ball_positions()
        return {
            "outcome": outcome,
            "state_index": state_index(self._features),
            "admissible": admissible(self._features),
            "module": module,
            "fallback": fallback,
            "capped": capped,
            "decisions": self._decisions,
            "sensor_steps": steps,
            "sensor_steps_total": self._sensor_steps_total,
            "balls_near_stick": self._balls_near_stick(balls),
            "robot_pose": self._world.pose,
            "ball_positions": balls,
        }
