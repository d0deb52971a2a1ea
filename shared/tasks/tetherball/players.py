"""The two players: what each one wants its arm to do during its turn.

A player is asked for its arm's desired joint state at every physics step of its turn
(:meth:`TurnPlayer.desired`); the world's PD controller with gravity compensation and the
series-elastic drive then try to follow it.

- :class:`AnalyticalPlayer` (Section III): predicts the ball with the mechanical model
  (:mod:`.model`, eqs. 1-5) from the camera's estimates, takes the first point where the
  predicted ball crosses the vertical half-plane through the pole and its own base, solves the
  arm's inverse kinematics there within the joint limits (eq. 6), and strokes to that posture
  with a minimum-jerk quintic that arrives at the predicted time with the paddle swinging in
  its hitting direction, then returns to rest with another quintic. It replans from fresh
  estimates every ``replan_s`` until the stroke is committed.
- :class:`DMPPlayer` (Section IV): one DMP per joint (eq. 7) from the rest posture back to it,
  shaped by the action theta that the learned policy drew for this turn's context;
  :class:`DMPStroke` says how theta maps to it (the weights, and optionally the tempo).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Protocol

import numpy as np

from shared.tasks.tetherball import dmp
from shared.tasks.tetherball.dmp import DMPParams
from shared.tasks.tetherball.model import predict, state_from_ball, winding_sense
from shared.tasks.tetherball.params import N_JOINTS, TetherballParams
from shared.tasks.tetherball.world import base_position, base_yaw


@dataclasses.dataclass(frozen=True)
class BallEstimate:
    """What the camera and the UKF say at one instant."""

    position: np.ndarray  # [3]
    velocity: np.ndarray  # [3]
    pivot_height: float
    winding_angle: float  # the ball's unwrapped angle round the pole from the tie (rad)


class TurnPlayer(Protocol):
    def desired(self, t: float, estimate: BallEstimate | None) -> tuple[np.ndarray, np.ndarray]:
        """(q_des, qd_des) at ``t`` seconds into the turn; ``estimate`` is the newest camera
        estimate when one arrived this step, else None."""
        ...


# -- kinematics --------------------------------------------------------------------------------


def inverse_kinematics(world: TetherballParams, player: int, target: np.ndarray) -> np.ndarray:
    """Joint angles [4] that put the paddle's centre at ``target`` [3] with the paddle level
    and pointing away from the base, elbow down; clipped to the joint limits (eq. 6), and a
    target out of reach is replaced by the nearest reachable point along the same line."""
    shoulder = base_position(world, player) + np.array([0.0, 0.0, world.shoulder_offset])
    rel = target - shoulder
    heading = math.atan2(rel[1], rel[0])
    yaw = math.remainder(heading - base_yaw(player), math.tau)
    reach = math.hypot(rel[0], rel[1]) - 0.5 * world.paddle_length
    drop = -rel[2]
    l1, l2 = world.upper_arm, world.forearm
    distance = math.hypot(reach, drop)
    distance = min(max(distance, abs(l1 - l2) + 1e-3), l1 + l2 - 1e-3)
    cos_elbow = (distance**2 - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    elbow = math.acos(max(-1.0, min(1.0, cos_elbow)))
    shoulder_pitch = math.atan2(drop, reach) - math.atan2(
        l2 * math.sin(elbow), l1 + l2 * math.cos(elbow)
    )
    wrist = -(shoulder_pitch + elbow)
    q = np.array([yaw, shoulder_pitch, elbow, wrist])
    return np.clip(q, world.joint_lower, world.joint_upper)


def crosses_half_plane(player: int, previous: np.ndarray, position: np.ndarray) -> bool:
    """Whether a ball moving from ``previous`` to ``position`` [3] crosses the player's
    half-plane: y = 0, on the player's side of the pole."""
    side = -1.0 if player == 0 else 1.0
    return bool(position[0] * side > 0 and (previous[1] > 0) != (position[1] > 0))


def hitting_plane_crossing(player: int, positions: np.ndarray) -> int | None:
    """The index of the first predicted position [n, 3] past the player's half-plane, or
    None."""
    for i in range(1, len(positions)):
        if crosses_half_plane(player, positions[i - 1], positions[i]):
            return i
    return None


# -- the analytical player ---------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AnalyticalSettings:
    """The hand-tuned numbers of the analytical player."""

    swing_speed: float = 1.5
    """Paddle speed at the interception (m/s), in the player's hitting direction. Tuned:
    ``zenrl tune --task tetherball --policy analytical --grid swing_speed=1.5,2,2.5,3 --grid
    commit_s=0.15,0.25 --episodes 60 --objective success`` (docs/results/tetherball.md)."""
    horizon_s: float = 1.6
    """How far ahead the model is integrated when searching for the interception."""
    prediction_dt: float = 1.0 / 60.0
    replan_s: float = 0.1
    """Replan from fresh estimates this often ..."""
    commit_s: float = 0.25
    """... until the interception is this close; then the stroke is committed."""
    return_s: float = 0.6
    """Duration of the quintic from the hit back to rest."""
    min_stroke_s: float = 0.2
    """A stroke is never planned shorter than this (the arm cannot get there faster)."""


class AnalyticalPlayer:
    """Model-based prediction, interception in the fixed plane, IK and minimum-jerk strokes."""

    def __init__(
        self, world: TetherballParams, player: int, settings: AnalyticalSettings | None = None
    ) -> None:
        self.world, self.player = world, player
        self.settings = settings or AnalyticalSettings()
        self.rest = np.asarray(world.rest_posture, float)
        self._segments: list[tuple[float, float, np.ndarray]] = []  # (start, end, coefficients)
        self._last_plan = -math.inf
        self._committed = False
        self.hit_time: float | None = None
        self.hit_point: np.ndarray | None = None

    def desired(self, t: float, estimate: BallEstimate | None) -> tuple[np.ndarray, np.ndarray]:
        s = self.settings
        if estimate is not None and not self._committed and t - self._last_plan >= s.replan_s:
            self._plan(t, estimate)
        return self._evaluate(t)

    def _evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        q, qd, _ = self._state_at(t)
        return q, qd

    def _state_at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        for start, end, c in self._segments:
            if t <= end:
                q, qd, qdd = dmp.evaluate_polynomial(c, [min(max(t, start), end) - start])
                return q[0], qd[0], qdd[0]
        return self.rest.copy(), np.zeros(N_JOINTS), np.zeros(N_JOINTS)

    def _plan(self, t: float, estimate: BallEstimate) -> None:
        s, w = self.settings, self.world
        self._last_plan = t
        sigma = winding_sense(estimate.winding_angle)
        state = state_from_ball(
            estimate.position, estimate.velocity, estimate.pivot_height, sigma, w.pole_radius
        )
        crossing = functools.partial(crosses_half_plane, self.player)
        with np.errstate(all="ignore"):  # a bad estimate may send the model off its domain
            positions, _ = predict(
                state, w.pole_radius, s.horizon_s, s.prediction_dt, crossing, estimate.winding_angle
            )
        index = hitting_plane_crossing(self.player, positions)
        if index is None:
            return  # nothing to intercept within the horizon: keep the current plan
        arrival = t + (index + 1) * s.prediction_dt
        lead = arrival - t
        if lead < s.min_stroke_s and self._segments:
            self._committed = True
            return
        target = positions[index]
        q_hit = inverse_kinematics(w, self.player, target)
        yaw_rate = self._yaw_rate(q_hit)
        qd_hit = np.array([yaw_rate, 0.0, 0.0, 0.0])
        q0, qd0, qdd0 = self._state_at(t)
        duration = max(lead, s.min_stroke_s)
        out = dmp.minimum_jerk_coefficients(q0, q_hit, duration, qd0, qd_hit, qdd0, 0.0)
        back = dmp.minimum_jerk_coefficients(q_hit, self.rest, s.return_s, qd_hit, 0.0, 0.0, 0.0)
        self._segments = [(t, t + duration, out), (t + duration, t + duration + s.return_s, back)]
        self.hit_time, self.hit_point = t + duration, target
        if lead <= s.commit_s:
            self._committed = True

    def _yaw_rate(self, q_hit: np.ndarray) -> float:
        """The base yaw rate that moves the paddle at ``swing_speed`` in the hitting direction:
        the ball must wind clockwise for player 0 and counter-clockwise for player 1, and on
        its half-plane that means +y for both; yaw turns player 0's arm toward +y, player 1's
        toward -y."""
        w = self.world
        l1, l2 = w.upper_arm, w.forearm
        reach = l1 * math.cos(q_hit[1]) + l2 * math.cos(q_hit[1] + q_hit[2]) + 0.5 * w.paddle_length
        toward_plus_y = 1.0 if self.player == 0 else -1.0
        return toward_plus_y * self.settings.swing_speed / max(reach, 0.2)


# -- the learned player ------------------------------------------------------------------------


class DMPPlayer:
    """Follows the DMP rollout of ``theta`` from rest to rest; rests after its stroke."""

    def __init__(self, world: TetherballParams, params: DMPParams, theta: np.ndarray) -> None:
        self.rest = np.asarray(world.rest_posture, float)
        self.dt = world.time_step
        q, qd, _ = dmp.rollout(params, np.asarray(theta, float), self.rest, self.rest, self.dt)
        self.q, self.qd = q, qd

    def desired(self, t: float, estimate: BallEstimate | None) -> tuple[np.ndarray, np.ndarray]:
        k = int(round(t / self.dt))
        if k >= len(self.q):
            return self.q[-1].copy(), np.zeros(N_JOINTS)  # the DMP's module note: hold the end
        return self.q[k], self.qd[k]


TEMPO_REFERENCE_S = 0.7
"""With a learned tempo, a demonstration is time-scaled so that its hit falls this long into
the canonical stroke: about the analytical player's typical interception time on the env's
turns with a 0.1 s context delay, and where :class:`~.dmp.DMPParams`' 1.5 s stroke puts its
swing out."""
TEMPO_LIMIT = math.log(2.0)
"""|log tau| bound: a stroke runs between half and twice its canonical speed."""


@dataclasses.dataclass(frozen=True)
class DMPStroke:
    """How the learned player's action theta becomes a stroke.

    Without ``tempo`` theta is the DMPs' weights, joint after joint, at the paper's tau = 1.
    With it, one last entry is log tau: the policy then picks the stroke's execution speed
    from the context as well as its shape (Section IV-B: the robot "needs to adapt shape and
    execution speed of the DMPs according to new contexts"). When the ball arrives depends on
    the context far more simply than the weights that would move a swing earlier or later:
    shifting a bump in time is not linear in the weights of fixed bases, so a linear policy
    over weights alone averages two demonstrated timings into a blurred stroke, while a
    linear policy over log tau moves the hit.
    """

    dmp: DMPParams
    tempo: bool = False

    @property
    def size(self) -> int:
        """Length of theta."""
        return N_JOINTS * self.dmp.n_basis + int(self.tempo)

    def params(self, theta: np.ndarray) -> DMPParams:
        """The DMP that ``theta`` runs: its tempo's tau (clipped to the bound), else 1."""
        return self._at_log_tau(float(theta[-1])) if self.tempo else self.dmp

    def _at_log_tau(self, log_tau: float) -> DMPParams:
        log_tau = min(max(log_tau, -TEMPO_LIMIT), TEMPO_LIMIT)
        return dataclasses.replace(self.dmp, tau=math.exp(log_tau))

    def player(self, world: TetherballParams, theta: np.ndarray) -> DMPPlayer:
        """The stroke ``theta`` describes, on ``world``'s arm."""
        theta = np.asarray(theta, float).reshape(-1)
        if theta.size != self.size:
            raise ValueError(f"theta must have {self.size} entries, got {theta.size}")
        return DMPPlayer(world, self.params(theta), theta[: N_JOINTS * self.dmp.n_basis])

    def demonstrated_params(self, hit_time: float | None) -> DMPParams:
        """The DMP a demonstration whose hit came ``hit_time`` s into the turn is imitated
        with: scaled so that the hit falls at :data:`TEMPO_REFERENCE_S` of canonical time (tau
        = 1 without a tempo, or when the demonstration planned no hit). For a hit earlier than
        about 0.53 s (tau above 1.33) the analytical player's 0.6 s return takes more than the
        stroke's remaining 0.8 s of canonical time, so its imitation ends before the arm is
        back at rest."""
        if not self.tempo or hit_time is None or hit_time <= 0.0:
            return self.dmp
        return self._at_log_tau(math.log(TEMPO_REFERENCE_S / hit_time))

    def action(self, weights: np.ndarray, params: DMPParams) -> np.ndarray:
        """theta of a stroke with DMP ``weights`` run as ``params`` (its tau, with a tempo)."""
        flat = np.asarray(weights, float).reshape(-1)
        return np.append(flat, math.log(params.tau)) if self.tempo else flat
