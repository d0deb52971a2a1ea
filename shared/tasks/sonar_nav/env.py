"""``zenrl/SonarNav-v0``: a MagellanPro-like robot finds its way to a goal by sonar and odometry.

The env is a thin stateful shell: geometry lives in :mod:`shared.tasks.sonar_nav.world`, the
paper's state description in :mod:`shared.tasks.sonar_nav.discretize`, and the sonar's error
model in :func:`sonar_pings` below. The true pose and the odometric pose are kept apart: the
world moves the true one, the goal offsets come from odometry, so odometry error accumulates
exactly as on the real robot (Section 2.6.3).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from shared.tasks.sonar_nav.discretize import (
    N_RANGE_BINS,
    N_SONAR_BINS,
    overlap_views,
    state_index,
    state_vector,
)
from shared.tasks.sonar_nav.world import (
    DEFAULT_GOAL,
    LAYOUTS,
    PERSON_RADIUS,
    ROBOT_RADIUS,
    PersonPath,
    World,
    crossing_segment,
    random_layout,
)

ENV_ID = "zenrl/SonarNav-v0"
MAX_EPISODE_STEPS = 100  # the paper sets no limit; ours is ~10x RuleNavigation's path
ACTIONS = ("left", "straight", "right")
N_SONARS = 16
SONAR_SPACING = 2.0 * math.pi / N_SONARS  # 22.5 deg: sensors and bump panels alike
STATE_SLICE = slice(0, 9)
SONAR_SLICE = slice(9, 25)
GOAL_SLICE = slice(25, 27)
OBS_SIZE = 27
# A yielding person stops rather than pass closer than this to the robot (centre to centre):
# the two bodies plus a step of 0.25 m. People step aside for robots; the robot can still
# drive into a person who stands waiting, and the person fills the robot's sonar.
YIELD_DISTANCE = ROBOT_RADIUS + PERSON_RADIUS + 0.25
GOAL_BOUND = 20.0


@dataclass(frozen=True)
class SonarModel:
    """The sonar ring and its errors (Section 2.6.2)."""

    rays_per_sonar: int = 5
    cone_deg: float = 25.0
    min_range: float = 0.15
    max_range: float = 4.0
    noise_m: float = 0.01
    noise_per_m: float = 0.01
    specular_deg: float = 60.0
    specular_prob: float = 0.5
    dropout_prob: float = 0.01

    def ray_bearings(self) -> np.ndarray:
        """Body-frame bearing of every ray [16, rays]: the sensor's axis plus its cone offset."""
        half = math.radians(self.cone_deg) / 2.0
        offsets = np.linspace(-half, half, self.rays_per_sonar) if self.rays_per_sonar > 1 else [0]
        return np.arange(N_SONARS)[:, None] * SONAR_SPACING + np.asarray(offsets)[None, :]


def sonar_pings(
    distance: np.ndarray, cos_incidence: np.ndarray, model: SonarModel, rng: np.random.Generator
) -> np.ndarray:
    """Three pings [3, 16] of ranges from one scan's ray hits [16, rays] (inf = no hit).

    The robot stands still while it pings, so the three pings share the geometry and differ
    only in their errors. A ray meeting its surface beyond ``specular_deg`` bounces away with
    ``specular_prob``; a sensor reads its nearest echo, with Gaussian error growing with range;
    with ``dropout_prob`` it hears nothing. No echo reads ``max_range``; too close reads
    ``min_range``.
    """
    glancing = cos_incidence < math.cos(math.radians(model.specular_deg))
    bounced = glancing & (rng.random((3, *distance.shape)) < model.specular_prob)
    nearest = np.where(bounced, np.inf, distance).min(axis=-1)
    nearest[rng.random(nearest.shape) < model.dropout_prob] = np.inf
    echo = np.isfinite(nearest) & (nearest <= model.max_range)
    clean = np.where(echo, nearest, model.max_range)
    noisy = clean + rng.standard_normal(clean.shape) * (model.noise_m + model.noise_per_m * clean)
    return np.clip(np.where(echo, noisy, model.max_range), model.min_range, model.max_range)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def bump_panels(contact_bearing: float | None) -> np.ndarray:
    """The 16 bump panels, True for the one(s) facing a contact at this body-frame bearing."""
    if contact_bearing is None:
        return np.zeros(N_SONARS, dtype=bool)
    offset = np.arange(N_SONARS) * SONAR_SPACING - contact_bearing
    gap = np.abs((offset + math.pi) % (2.0 * math.pi) - math.pi)
    return gap <= SONAR_SPACING / 2.0 + 1e-9


class SonarNavEnv(gym.Env[np.ndarray, np.int64]):
    """Navigate a round robot to a goal by sonar and odometry, without bumping into anything.

    ## Description
    The task of "Q-Learning with a teacher" (Sections 3-5): a MagellanPro-like differential-drive
    robot (0.406 m across, 16 sonars, 16 bump panels) starts at the origin heading +x and must
    reach a goal given in its start frame, by default (1, -1), in a room with obstacles. It
    knows where it is only by odometry, which drifts from the true pose. pybullet provides the
    geometry (collision sweep, sonar rays); the robot is kinematic.

    ## Action Space
    ``Discrete(3)``, ``ACTIONS = ("left", "straight", "right")``: turn 30 deg left
    (counter-clockwise) in place then move 0.20 m; move 0.20 m straight; turn 30 deg right then
    move. True turns err by N(0, 3 deg) plus a per-episode bias ~ N(0, 1 deg); true distances by
    a factor 1 + N(0, 0.05). Odometry integrates the commanded motion with encoder noise
    N(0, 1 deg) and 1 + N(0, 0.01), so it does not see the slip. A move that would make the body
    intersect a wall, an obstacle or the person is stopped at the last free pose, swept in
    substeps of at most 2.5 cm: a bump.

    ## Observation Space
    ``Box(27,)`` float32:

    | slice | content |
    |---|---|
    | ``STATE_SLICE`` 0:9 | the paper's state: 7 sonar bins 0..3 at bearings -67.5..+67.5 deg, |
    | | right to left; goal bin x, goal bin y, -4..4 |
    | ``SONAR_SLICE`` 9:25 | raw ranges of the front-view ping, metres, sensor i at bearing |
    | | i * 22.5 deg counter-clockwise from straight ahead |
    | ``GOAL_SLICE`` 25:27 | odometric goal offset in the robot frame, x ahead, y left, metres, |
    | | clipped to +-20 |

    Each decision takes three pings (Fig. 12): the left view (sensors 0..4) from the first, the
    front view (14, 15, 0, 1, 2) from the second, the right view (12..15, 0) from the third; the
    nine bearings -90..+90 deg take the smallest reading, and the +-90 deg ones are dropped.
    Range bins: < 0.20, 0.20-0.35, 0.35-0.60, > 0.60 m (the paper's values 1-4, here 0-3). Goal
    bins: magnitude 0 within 0.10 m, then 0.30, 0.65, 1.00 m edges (a fifth magnitude beyond the
    paper's list, which its 9 x 9 table and its own example need; see ``discretize``). Sonars
    read 0.15-4.0 m from the body surface with N(0, 0.01 + 0.01 r) m error, each of 5 rays over a
    25 deg cone bouncing off with p = 0.5 beyond 60 deg incidence, a whole sensor deaf with
    p = 0.01. ``state_index`` maps the first nine entries to one of ``N_STATES`` = 4^7 * 9^2.

    ## Rewards
    -1 per move, -200 for a bump, +200 for reaching the goal (Section 3 and 5.2).

    ## Starting State
    True and odometric pose (0, 0, 0). The layout is fixed by ``layout`` unless ``randomize``;
    the per-episode turn bias and the person's phase are drawn from ``np_random``.

    ## Episode End
    Terminated on a bump (``info["outcome"] == "bump"``) or when the robot *believes* it is
    there: odometric goal distance < ``goal_radius`` ("goal"; ``info["true_goal_distance"]`` says
    how close it really is). Truncated after ``MAX_EPISODE_STEPS`` = 100 moves by the
    registration's time limit; the env labels that move "timeout" itself (others "running").

    ## Arguments
    ``layout``: "paper" (default: room x in [-0.6, 1.8], y in [-1.8, 0.6], one 0.3 m box at
    (0.75, -0.2)), "blocked" (plus a box at (0.5, -0.5) on the direct path) or "empty".
    ``start``: the robot's start pose (x, y, heading in degrees) in the room, default the origin
    heading +x; odometry counts from it. ``goal``: (x, y) in the start frame, default (1, -1).
    ``randomize``: every reset draws 1-4 boxes and a goal 0.8-1.6 m away
    (``world.random_layout``). ``moving_obstacle``: a person
    (cylinder, r = 0.2 m) paces at ``person_speed`` = 0.3 m/s across the start-goal line, each
    move lasting ``move_duration_s`` = 1.5 s of world time; the sonar sees it and the robot can
    bump into it. With ``person_yields`` (default) the person waits where it is rather than
    walk within ``YIELD_DISTANCE`` of the robot during a move (``person_yields=False``: it walks
    on regardless, and runs the robot over from the side). The motion and sonar parameters
    above are arguments with those defaults.

    ## Version History
    * v0: initial version, after Sections 2.6, 3 and 5 of the paper.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        layout: str = "paper",
        start: Sequence[float] | None = None,
        goal: tuple[float, float] | None = None,
        randomize: bool = False,
        moving_obstacle: bool = False,
        step_length: float = 0.20,
        turn_deg: float = 30.0,
        turn_noise_deg: float = 3.0,
        turn_bias_deg: float = 1.0,
        distance_noise: float = 0.05,
        odom_turn_noise_deg: float = 1.0,
        odom_distance_noise: float = 0.01,
        goal_radius: float = 0.15,
        person_speed: float = 0.3,
        person_yields: bool = True,
        move_duration_s: float = 1.5,
        rays_per_sonar: int = 5,
        cone_deg: float = 25.0,
        min_range: float = 0.15,
        max_range: float = 4.0,
        specular_deg: float = 60.0,
        specular_prob: float = 0.5,
        dropout_prob: float = 0.01,
        render_mode: str | None = None,
    ) -> None:
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r}; known: {sorted(LAYOUTS)}")
        if step_length <= 0.0 or goal_radius <= 0.0 or not 0.0 < min_range < max_range:
            raise ValueError("step_length, goal_radius and 0 < min_range < max_range required")
        self.render_mode = render_mode
        self.layout_name, self.randomize, self.moving_obstacle = layout, randomize, moving_obstacle
        self.fixed_goal = (float(goal[0]), float(goal[1])) if goal is not None else DEFAULT_GOAL
        if start is not None and len(start) != 3:
            raise ValueError(f"start must be (x, y, heading_deg), got {start!r}")
        if start is not None and randomize:
            raise ValueError("start is fixed at the origin when randomize draws the room")
        sx, sy, sh = start if start is not None else (0.0, 0.0, 0.0)
        self.start_pose = (float(sx), float(sy), math.radians(float(sh)))
        self.step_length, self.goal_radius = float(step_length), float(goal_radius)
        self.turns = tuple(math.radians(d) for d in (turn_deg, 0.0, -turn_deg))
        self.turn_noise = math.radians(turn_noise_deg)
        self.turn_bias_std = math.radians(turn_bias_deg)
        self.distance_noise = float(distance_noise)
        self.odom_turn_noise = math.radians(odom_turn_noise_deg)
        self.odom_distance_noise = float(odom_distance_noise)
        self.person_speed, self.move_duration = float(person_speed), float(move_duration_s)
        self.person_yields = bool(person_yields)
        self.sonar = SonarModel(
            rays_per_sonar,
            cone_deg,
            min_range,
            max_range,
            specular_deg=specular_deg,
            specular_prob=specular_prob,
            dropout_prob=dropout_prob,
        )
        self._ray_bearings = self.sonar.ray_bearings()
        self._mount_bearings = np.repeat(np.arange(N_SONARS) * SONAR_SPACING, rays_per_sonar)

        self.action_space = spaces.Discrete(len(ACTIONS))
        low = np.zeros(OBS_SIZE, dtype=np.float32)
        high = np.zeros(OBS_SIZE, dtype=np.float32)
        high[:N_SONAR_BINS] = N_RANGE_BINS - 1
        low[N_SONAR_BINS:9], high[N_SONAR_BINS:9] = -4.0, 4.0
        high[SONAR_SLICE] = max_range
        low[GOAL_SLICE], high[GOAL_SLICE] = -GOAL_BOUND, GOAL_BOUND
        self.observation_space = spaces.Box(low, high, dtype=np.float32)

        self._world = World()
        self._goal = self.fixed_goal
        self._goal_world = self.fixed_goal
        self._true = (0.0, 0.0, 0.0)
        self._odom = (0.0, 0.0, 0.0)
        self._bias = 0.0
        self._time = 0.0
        self._person_time = 0.0  # the person's own clock: it stands still while it yields
        self._moves = 0
        self._person: PersonPath | None = None

    # -- the gymnasium contract ------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        if self.randomize:
            layout, self._goal = random_layout(rng)
        else:
            layout, self._goal = LAYOUTS[self.layout_name], self.fixed_goal
        self._world.set_layout(layout)
        self._true, self._odom = self.start_pose, (0.0, 0.0, 0.0)
        self._goal_world = self._start_to_world(self._goal)
        self._bias = float(rng.normal(0.0, self.turn_bias_std))
        self._time, self._person_time, self._moves = 0.0, 0.0, 0
        if self.moving_obstacle:
            a, b = crossing_segment(self._goal_world, layout.room, start=self.start_pose[:2])
            period = 2.0 * math.dist(a, b) / self.person_speed
            self._person = PersonPath(a, b, self.person_speed, float(rng.uniform(0.0, period)))
        obs, state = self._observe()
        return obs, self._info(state, "running", None)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        index = int(action)
        if not 0 <= index < len(ACTIONS):
            raise ValueError(f"action {action!r} outside Discrete({len(ACTIONS)})")
        command = self.turns[index]
        e_turn, e_dist, e_odom_turn, e_odom_dist = self.np_random.standard_normal(4)
        x, y, heading = self._true
        heading = _wrap(heading + command + self.turn_noise * e_turn + self._bias)
        distance = max(0.0, self.step_length * (1.0 + self.distance_noise * e_dist))
        person = self._person_for_move(x, y)
        sweep = self._world.sweep(
            x, y, heading, distance, person, self._person_time, self.move_duration
        )
        moved = sweep.fraction * distance
        self._true = (x + moved * math.cos(heading), y + moved * math.sin(heading), heading)
        # The encoders count what the wheels did, stopped short or not, but not the slip.
        ox, oy, oh = self._odom
        oh = _wrap(oh + command + self.odom_turn_noise * e_odom_turn)
        counted = sweep.fraction * self.step_length * (1.0 + self.odom_distance_noise * e_odom_dist)
        self._odom = (ox + counted * math.cos(oh), oy + counted * math.sin(oh), oh)
        self._time += self.move_duration
        if person is not None and person is self._person:
            self._person_time += self.move_duration
        self._moves += 1

        obs, state = self._observe()
        contact = None
        if sweep.contact_direction is not None:
            contact = _wrap(sweep.contact_direction - heading)
            reward, terminated, outcome = -200.0, True, "bump"
        elif self._odom_goal_distance() < self.goal_radius:
            reward, terminated, outcome = 200.0, True, "goal"
        else:
            reward, terminated = -1.0, False
            outcome = "timeout" if self._moves >= MAX_EPISODE_STEPS else "running"
        return obs, reward, terminated, False, self._info(state, outcome, contact)

    def close(self) -> None:
        self._world.close()

    def _person_for_move(self, x: float, y: float) -> PersonPath | None:
        """The person's path during the next move; a yielding person who would come within
        ``YIELD_DISTANCE`` of the robot's body stands still instead (a path of one point)."""
        path = self._person
        if path is None or not self.person_yields:
            return path
        for k in range(5):
            px, py = path.position(self._person_time + self.move_duration * k / 4)
            if math.hypot(px - x, py - y) < YIELD_DISTANCE:
                here = path.position(self._person_time)
                return PersonPath(here, here, 0.0, 0.0)
        return path

    # -- sensing ---------------------------------------------------------------------------------
    def _start_to_world(self, point: tuple[float, float]) -> tuple[float, float]:
        """A point of the start frame (where odometry begins) in room coordinates."""
        sx, sy, sh = self.start_pose
        c, s = math.cos(sh), math.sin(sh)
        return sx + c * point[0] - s * point[1], sy + s * point[0] + c * point[1]

    def _odom_goal_distance(self) -> float:
        return math.hypot(self._goal[0] - self._odom[0], self._goal[1] - self._odom[1])

    def _goal_offset(self) -> tuple[float, float]:
        """Where odometry says the goal is: x ahead, y left, in the believed robot frame."""
        ox, oy, oh = self._odom
        dx, dy = self._goal[0] - ox, self._goal[1] - oy
        c, s = math.cos(oh), math.sin(oh)
        return c * dx + s * dy, c * dy - s * dx

    def _observe(self) -> tuple[np.ndarray, np.ndarray]:
        x, y, heading = self._true
        if self._person is not None:
            self._world.set_person(*self._person.position(self._person_time))
        mounts = heading + self._mount_bearings
        origins = np.column_stack(
            [x + ROBOT_RADIUS * np.cos(mounts), y + ROBOT_RADIUS * np.sin(mounts)]
        )
        distance, cos_incidence = self._world.cast_rays(
            origins, heading + self._ray_bearings.ravel(), self.sonar.max_range
        )
        shape = self._ray_bearings.shape
        pings = sonar_pings(
            distance.reshape(shape), cos_incidence.reshape(shape), self.sonar, self.np_random
        )
        dx, dy = self._goal_offset()
        state = state_vector(overlap_views(pings[0], pings[1], pings[2]), dx, dy)
        obs = np.empty(OBS_SIZE, dtype=np.float32)
        obs[STATE_SLICE] = state
        obs[SONAR_SLICE] = pings[1]
        obs[GOAL_SLICE] = np.clip((dx, dy), -GOAL_BOUND, GOAL_BOUND)
        return obs, state

    def _info(self, state: np.ndarray, outcome: str, contact: float | None) -> dict[str, Any]:
        gx, gy = self._goal_world
        return {
            "outcome": outcome,
            "state_index": state_index(state),
            "bump_panels": bump_panels(contact),
            "true_pose": self._true,
            "odom_pose": self._odom,
            "true_goal_distance": math.hypot(gx - self._true[0], gy - self._true[1]),
            "goal": self._goal,
        }
