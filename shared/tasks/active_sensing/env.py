"""``zenrl/ActiveSensing-v0``: where a soccer robot should look while it walks to the ball and
kicks it at the goal (Kwok and Fox, "Reinforcement Learning for Sensing Strategies", IROS 2004).

The env is a thin shell over :mod:`.world` (the truth), :mod:`.estimators` (the robot's
particle and IMM filters) and :mod:`.motion` (the fixed motion controller, Fig. 2(b)); only the
head's target is the agent's to choose.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from shared.tasks.active_sensing import estimators as est
from shared.tasks.active_sensing.contact import grab_and_kick, terminal_reward, touches_ball
from shared.tasks.active_sensing.motion import (
    choose_dock,
    docking_options,
    head_target,
    relative_bearings,
    walk_command,
)
from shared.tasks.active_sensing.opponent import (
    Opponent,
    OpponentInfo,
    hides,
    opponent_walk,
    roll_free,
    view_clearance,
)
from shared.tasks.active_sensing.params import (
    BALL,
    HARD_WORLD,
    N_TARGETS,
    TARGET_NAMES,
    WorldParams,
    world_params,
)
from shared.tasks.active_sensing.world import (
    WalkBias,
    clip_command,
    detect,
    elevation,
    move_pan,
    walk,
)

ENV_ID = "zenrl/ActiveSensing-v0"
HARD_ENV_ID = "zenrl/ActiveSensingHard-v0"
MAX_EPISODE_STEPS = 120  # decisions of 0.5 s: one minute

# Observation layout (the augmented state of Section IV-B, then what the features and the
# hand-tuned policies need to know about each sensing action).
OBS_BALL_DISTANCE, OBS_BALL_ANGLE, OBS_GOAL_ANGLE = 0, 1, 2
OBS_H_ROBOT, OBS_H_BALL, OBS_H_GOAL_ANGLE, OBS_PAN = 3, 4, 5, 6
OBS_BEARINGS = slice(7, 7 + N_TARGETS)
OBS_DIM = 7 + N_TARGETS
OBS_NAMES = (
    "d_b",
    "theta_b",
    "theta_p",
    "H_r",
    "H_b",
    "H_bp",
    "pan",
    *(f"bearing_{name}" for name in TARGET_NAMES),
)
# With ``opponent=True`` three more: the ball's estimated speed and the opponent features.
OBS_BALL_SPEED, OBS_OPPONENT_SEEN, OBS_OPPONENT_UNSEEN = OBS_DIM, OBS_DIM + 1, OBS_DIM + 2
OPPONENT_OBS_NAMES = ("v_b", "o_d", "o_u")
OPPONENT = N_TARGETS  # the opponent's index among the camera's objects (not a sensing action)


class ActiveSensingEnv(gym.Env):
    """Where a legged soccer robot points its camera on its way to kick the ball into the goal.

    ## Description
    A robot and a ball are placed at random on the 440 x 290 cm field; a fixed motion
    controller walks the robot to one of three docking positions using the *mean estimates* of
    its particle filter (pose) and IMM Kalman filter (ball), grabs the ball and kicks it
    straight or with a head kick to the left or right toward the opponent goal at x = +220 cm.
    Every 0.5 s the agent chooses what the head looks at; a head controller turns the pan
    (finite speed, +-88 degrees) toward that object's most likely position. The world runs
    ``frames_per_decision`` camera frames per decision; each frame the robot walks (biased,
    noisy), the filters predict from odometry and update on whatever the camera detects (any
    objects inside the 56.9 degree view cone and range, each with a detection probability and
    range/bearing noise growing with distance).

    ## Action Space
    ``Discrete(9)``: look at the ball, one of the six markers (centre line left/right,
    opponent corners left/right, own corners left/right) or one of the two goals
    (:data:`~shared.tasks.active_sensing.params.TARGET_NAMES`).

    ## Observation Space
    ``Box(16)`` float32, all from the robot's estimates (never the truth): ``d_b`` (cm) and
    ``theta_b`` (rad) of the ball, ``theta_p`` the goal's relative angle, the entropies ``H_r``
    (particles in a 3-D grid of ``entropy_cell_cm`` x ``entropy_cell_cm`` x
    ``entropy_cell_deg``), ``H_b`` (the ball estimate's Gaussian entropy, closed form) and
    ``H_bp`` (the particles' orientation to the goal, in ``entropy_cell_deg`` bins), the head's
    ``pan``, and the estimated bearing of each of the nine targets from the body heading. With
    ``opponent=True``, ``Box(19)``: also the ball's estimated speed ``v_b`` (cm/s), ``o_d``
    (cm from the ball of the opponent last seen, shrinking at its top speed while unseen) and
    ``o_u`` (cm around the ball known free of opponents: the ball was in view, no opponent
    was), as in the paper's opponent experiment.

    ## Rewards
    -0.05 per decision; +4 for a goal; a miss earns 1.5 next to a post falling linearly to 0.1
    at 50 cm and beyond (measured where the ball crosses the end line's extension, or where it
    stops or leaves the field first); -5 for a failed grab (the chin missed the ball, or a leg
    touched it); -5 when the ball is lost.

    ## Starting State
    Robot uniformly on the field (heading uniform), ball uniformly at least 50 cm away. The
    robot is put down by hand: its particle filter starts as a Gaussian belief of sd
    ``world.init_pose_sd`` / ``world.init_heading_sd_deg`` that the truth is drawn from; the
    ball filter at one detection's noise around the ball, and the
    head on the ball's estimate. The walk's bias is drawn per episode (a worn robot).

    ## Episode End
    Terminated on a kick (goal or miss; ``info`` has ``miss_distance``, ``kick`` 0/1/2 for
    straight/left/right, ``aim_error_deg`` and ``kick_distance``), a failed grab
    (``info["cause"]``: ``missed`` or ``touched``), or a lost ball: not detected for
    ``lost_timeout_s`` or the ball estimate's larger position sd above ``lost_sd_cm``.
    Truncated after 120 decisions (one minute) by the registration's time limit.

    ## Arguments
    ``world`` (:class:`~shared.tasks.active_sensing.params.WorldParams` or a dict of its
    fields: field, robot, camera, ball and kick numbers); ``n_particles`` (100);
    ``frames_per_decision`` (8: 16 processed frames per second, of the ERS-7 camera's 30;
    each frame also steers the walk, and at 4 even an oracle-triggered sensing rule scores
    fewer goals: docs/results/active_sensing.md); ``decision_s`` (0.5); ``lost_timeout_s``
    (4.0); ``lost_sd_cm`` (60.0); ``entropy_cell_cm`` (10.0);
    ``entropy_cell_deg`` (10.0); ``hard`` (False: True applies
    :data:`~shared.tasks.active_sensing.params.HARD_WORLD` under ``world``); ``opponent``
    (False: True adds the opponent of :mod:`.opponent`, whose body hides the ball, and three
    observations) and ``opponent_speed`` (25 cm/s); ``pf_motion_noise`` (0.35) and
    ``pf_drift`` (0.2 rad per metre): the particle filter's allowance for odometry error,
    relative per component and as heading drift per distance walked - wider than the
    per-frame noise, because the walk's bias is the same all episode and a filter that assumed
    independent errors would grow overconfident.

    ## Version History
    * v0: initial version, after Sections IV-V of the paper.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        world: WorldParams | Mapping[str, Any] | None = None,
        n_particles: int = 100,
        frames_per_decision: int = 8,
        decision_s: float = 0.5,
        lost_timeout_s: float = 4.0,
        lost_sd_cm: float = 60.0,
        entropy_cell_cm: float = 10.0,
        entropy_cell_deg: float = 10.0,
        hard: bool = False,
        opponent: bool = False,
        opponent_speed: float = 25.0,
        pf_motion_noise: float = 0.35,
        pf_drift: float = 0.2,
        render_mode: str | None = None,
    ) -> None:
        if n_particles < 2 or frames_per_decision < 1 or not decision_s > 0:
            raise ValueError("n_particles >= 2, frames_per_decision >= 1, decision_s > 0")
        if not (
            lost_timeout_s > 0 and lost_sd_cm > 0 and entropy_cell_cm > 0 and entropy_cell_deg > 0
        ):
            raise ValueError("lost_timeout_s, lost_sd_cm and the entropy cells must be > 0")
        self.world = world_params(world, HARD_WORLD if hard else None)
        self.n_particles, self.frames = int(n_particles), int(frames_per_decision)
        self.dt = float(decision_s) / self.frames
        self.lost_timeout_s, self.lost_sd_cm = float(lost_timeout_s), float(lost_sd_cm)
        self.cell_xy, self.cell_theta = float(entropy_cell_cm), math.radians(entropy_cell_deg)
        self.pf_motion_noise, self.pf_drift = float(pf_motion_noise), float(pf_drift)
        if not opponent_speed > 0:
            raise ValueError(f"opponent_speed must be > 0, got {opponent_speed}")
        self.opponent, self.opponent_speed = bool(opponent), float(opponent_speed)
        self.render_mode = render_mode
        self.action_space = spaces.Discrete(N_TARGETS)
        high = np.array(
            [1000.0, math.pi, math.pi, 30.0, 30.0, 30.0, math.pi]
            + [math.pi] * N_TARGETS
            + [1000.0, 500.0, 500.0] * self.opponent,
            np.float32,
        )
        low = -high
        low[OBS_BALL_DISTANCE] = 0.0
        low[OBS_H_ROBOT] = low[OBS_H_GOAL_ANGLE] = 0.0
        low[OBS_DIM:] = 0.0
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self._obs_low, self._obs_high = low, high
        self._landmarks = self.world.landmarks()
        # Every frame's target tables [ball, 8 landmarks (, opponent)], filled in place: the
        # true positions the camera sees, and the robot's estimates.
        self._truth = np.vstack(
            [np.zeros((1, 2)), self._landmarks, np.zeros((int(self.opponent), 2))]
        )
        self._visible = np.ones(self._truth.shape[0], bool)
        self._estimates = np.vstack([np.zeros((1, 2)), self._landmarks])
        self._ball_models = est.ball_models(
            self.dt, self.world.ball_friction, 60.0, 0.3, p_stop=0.1, p_start=0.01
        )

    # -- the gymnasium contract ------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        rng, w = self.np_random, self.world
        self._pose = np.array(
            [
                rng.uniform(-w.half_length + 30, w.half_length - 30),
                rng.uniform(-w.half_width + 30, w.half_width - 30),
                rng.uniform(-math.pi, math.pi),
            ]
        )
        while True:
            ball = np.array(
                [
                    rng.uniform(-w.half_length + 20, w.half_length - 20),
                    rng.uniform(-w.half_width + 20, w.half_width - 20),
                ]
            )
            if np.hypot(*(ball - self._pose[:2])) >= 50.0:
                break
        if options is not None and "robot" in options:  # a placed scene, for tests and figures
            self._pose = np.asarray(options["robot"], float).copy()
        if options is not None and "ball" in options:
            ball = np.asarray(options["ball"], float).copy()
        self._ball, self._ball_velocity = ball, np.zeros(2)
        self._opponent: Opponent | None = None
        self._opponent_info = OpponentInfo()
        if self.opponent:
            while True:
                spot = np.array(
                    [
                        rng.uniform(-w.half_length + 20, w.half_length - 20),
                        rng.uniform(-w.half_width + 20, w.half_width - 20),
                    ]
                )
                if np.hypot(*(spot - ball)) >= 60.0:
                    break
            self._opponent = Opponent(spot, False)
        self._bias = WalkBias.draw(w, rng)
        belief_sd = np.array([w.init_pose_sd, w.init_pose_sd, math.radians(w.init_heading_sd_deg)])
        believed = self._pose + belief_sd * rng.normal(size=3)
        self._particles = est.pf_init(believed, belief_sd, self.n_particles, rng)
        distance = float(np.hypot(*(ball - self._pose[:2])))
        sd = w.range_noise * distance + w.range_noise_floor
        start = ball + sd * rng.normal(size=2)
        self._belief = est.imm_init(start, np.eye(2) * sd * sd, 5.0, np.array([0.05, 0.95]))
        self._pan = head_target(w, est.pf_mean(self._particles), self._positions(), BALL)
        self._dock: int | None = None
        self._unseen_s = 0.0
        self._decisions = 0
        self._detections = np.zeros(N_TARGETS + self.opponent, np.int64)
        return self._obs(), self._info("running")

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        target = int(action)
        if not 0 <= target < N_TARGETS:
            raise ValueError(f"action {action!r} outside Discrete({N_TARGETS})")
        self._decisions += 1
        outcome, extra = "running", dict[str, Any]()
        for _ in range(self.frames):
            outcome, extra = self._frame(target)
            if outcome != "running":
                break
        if outcome == "running" and self._lost():
            outcome = "lost"
        reward = -0.05 + terminal_reward(outcome, extra.get("miss_distance", 0.0))
        return self._obs(), reward, outcome != "running", False, self._info(outcome, **extra)

    # -- one camera frame ------------------------------------------------------------------------
    def _frame(self, target: int) -> tuple[str, dict[str, Any]]:
        w, rng = self.world, self.np_random
        pose_est = est.pf_mean(self._particles)
        ball_est = est.imm_estimate(self._belief)[0][:2]
        options = docking_options(w, ball_est)
        self._dock = choose_dock(pose_est, options, self._dock)
        command, grab = walk_command(w, pose_est, ball_est, options[self._dock])
        if grab:
            return self._grab(self._dock)
        self._pose, odometry = walk(
            w, self._pose, clip_command(w, *command), self.dt, self._bias, rng
        )
        if self._opponent is not None:
            self._move_opponent_and_ball()
        if self._touching():
            return "failed_grab", {"cause": "touched"}
        particles = est.pf_predict(
            self._particles, odometry, rng, self.pf_motion_noise, self.pf_drift
        )
        pose_est, positions = est.pf_mean(particles), self._positions(ball_est)
        self._pan = move_pan(w, self._pan, head_target(w, pose_est, positions, target), self.dt)
        distance = math.hypot(
            positions[target, 0] - pose_est[0], positions[target, 1] - pose_est[1]
        )
        tilt = elevation(w, target, distance)
        truth = self._truth
        truth[BALL] = self._ball
        visible = self._visible
        if self._opponent is not None:
            truth[OPPONENT] = self._opponent.position
            # The opponent's body hides the ball behind it (the landmarks stand taller).
            visible[BALL] = not hides(
                self._pose[:2], self._opponent.position, self._ball, w.body_radius
            )
        self._belief = est.imm_predict(self._belief, self._ball_models)
        if self._opponent is not None:
            self._opponent_info = self._opponent_info.decay(self.opponent_speed, self.dt)
        ball_seen: Any = None
        opponent_seen: Any = None
        for d in detect(w, self._pose, self._pan, tilt, truth, visible, rng):
            self._detections[d.target] += 1
            if d.target == BALL:
                ball_seen = d
                self._ball_update(pose_est, d)  # the pose this frame's view was aimed from
            elif d.target == OPPONENT:
                opponent_seen = d
            else:
                landmark = self._landmarks[d.target - 1]
                # The filter trusts a detection a little less than the camera is worth.
                particles = est.pf_update(
                    particles, landmark, d.range, d.bearing, d.range_sd * 1.5, d.bearing_sd * 1.5
                )
        if est.effective_size(particles) < 0.5 * self.n_particles:
            particles = est.pf_roughen(est.pf_resample(particles, rng), rng)
        self._particles = particles
        self._unseen_s = 0.0 if ball_seen is not None else self._unseen_s + self.dt
        if self._opponent is not None:
            self._opponent_features(ball_seen, opponent_seen)
        return "running", {}

    def _move_opponent_and_ball(self) -> None:
        assert self._opponent is not None
        self._opponent, kicked = opponent_walk(
            self.world, self._opponent, self._ball, self.opponent_speed, self.dt, self.np_random
        )
        if kicked is not None:
            self._ball_velocity = kicked
        self._ball, self._ball_velocity = roll_free(
            self.world, self._ball, self._ball_velocity, self.dt
        )

    def _opponent_features(self, ball_seen: Any, opponent_seen: Any) -> None:
        """o_d from a seen opponent; o_u from a seen ball with no opponent beside it."""
        pose = est.pf_mean(self._particles)
        if opponent_seen is not None:
            angle = pose[2] + opponent_seen.bearing
            spot = pose[:2] + opponent_seen.range * np.array([math.cos(angle), math.sin(angle)])
            ball = est.imm_estimate(self._belief)[0][:2]
            self._opponent_info = self._opponent_info.saw_opponent(float(np.hypot(*(spot - ball))))
        elif ball_seen is not None:
            offset = float(est.wrap(ball_seen.bearing - self._pan))
            clearance = view_clearance(self.world, ball_seen.range, offset)
            self._opponent_info = self._opponent_info.saw_ball_alone(clearance)

    def _ball_update(self, pose_est: np.ndarray, d: Any) -> None:
        """A ball detection, put into field coordinates through the pose estimate."""
        angle = pose_est[2] + d.bearing
        c, s = math.cos(angle), math.sin(angle)
        z = pose_est[:2] + d.range * np.array([c, s])
        J = np.array([[c, -d.range * s], [s, d.range * c]])
        R = J @ np.diag([d.range_sd**2, d.bearing_sd**2]) @ J.T
        self._belief, _ = est.imm_update(self._belief, z, R)

    def _grab(self, dock: int) -> tuple[str, dict[str, Any]]:
        """Lower the chin: the true ball must sit in the mouth; then kick."""
        outcome, info, ball = grab_and_kick(
            self.world, self._pose, self._ball, dock, self.np_random
        )
        if ball is not None:
            self._ball = ball
        return outcome, info

    def _touching(self) -> bool:
        return touches_ball(self.world, self._pose, self._ball, self._ball_velocity)

    def _lost(self) -> bool:
        _, P = est.imm_estimate(self._belief)
        largest_sd = math.sqrt(max(float(np.linalg.eigvalsh(P[:2, :2])[-1]), 0.0))
        return self._unseen_s >= self.lost_timeout_s or largest_sd > self.lost_sd_cm

    # -- what the robot knows --------------------------------------------------------------------
    def _positions(self, ball: np.ndarray | None = None) -> np.ndarray:
        """Estimated positions [9, 2] of the targets: the ball's estimate, the known landmarks."""
        if ball is None:
            ball = est.imm_estimate(self._belief)[0][:2]
        positions = self._estimates.copy()
        positions[BALL] = ball
        return positions

    def _obs(self) -> np.ndarray:
        pose = est.pf_mean(self._particles)
        ball, P = est.imm_estimate(self._belief)
        rel = ball[:2] - pose[:2]
        bearings = relative_bearings(pose, self._positions(ball[:2]))
        goal = self.world.goal_centre - pose[:2]
        obs = np.empty(OBS_DIM + 3 * self.opponent, np.float32)
        obs[OBS_BALL_DISTANCE] = min(float(np.hypot(*rel)), 1000.0)
        obs[OBS_BALL_ANGLE] = bearings[BALL]
        obs[OBS_GOAL_ANGLE] = est.wrap(math.atan2(goal[1], goal[0]) - pose[2])
        obs[OBS_H_ROBOT] = est.pose_entropy(self._particles, self.cell_xy, self.cell_theta)
        obs[OBS_H_BALL] = np.clip(est.gaussian_entropy(P[:2, :2]), -30.0, 30.0)
        obs[OBS_H_GOAL_ANGLE] = est.goal_bearing_entropy(
            self._particles, self.world.goal_centre, self.cell_theta
        )
        obs[OBS_PAN] = self._pan
        obs[OBS_BEARINGS] = bearings
        if self.opponent:
            obs[OBS_BALL_SPEED] = float(np.hypot(*ball[2:]))
            obs[OBS_OPPONENT_SEEN] = self._opponent_info.seen_distance
            obs[OBS_OPPONENT_UNSEEN] = self._opponent_info.unseen_clearance
        return np.clip(obs, self._obs_low, self._obs_high)

    def _info(self, outcome: str, **extra: Any) -> dict[str, Any]:
        return {
            "outcome": outcome,
            "decisions": self._decisions,
            "robot_pose": self._pose.copy(),
            "ball": self._ball.copy(),
            "pose_estimate": est.pf_mean(self._particles),
            "detections": self._detections.copy(),
            "opponent_kicked": bool(self._opponent is not None and self._opponent.kicked),
            **extra,
        }
