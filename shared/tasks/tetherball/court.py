"""A tetherball court: the physics, the camera and its UKF, and the rules of a turn.

Both the single-player env (one turn per episode) and a full match run their turns here, so a
turn is judged the same way in learning, in evaluation and in matches:

- a turn starts when the previous player hit or missed (or the referee threw the ball);
- it ends when the active player's contact with the ball is over (``hit`` if the ball then
  winds in its direction, ``wrong_direction`` if not), or when the ball has gone
  ``miss_angle`` past the player's half-plane untouched, or after ``turn_limit_s`` (``miss``);
- it records the closest the paddle came to the ball (p1), the squared jerk of the player's
  desired trajectory (p2) and whether the arm struck its own pedestal (p4).

Randomness (the referee's throw, the camera's noise) comes from the generator passed in.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from shared.tasks.tetherball.estimator import PivotUKF
from shared.tasks.tetherball.params import TetherballParams
from shared.tasks.tetherball.players import BallEstimate, TurnPlayer
from shared.tasks.tetherball.rope import RopeState, free_length, pivot_point, unwound_rope
from shared.tasks.tetherball.world import (
    TetherballWorld,
    goes_players_way,
)

CONTEXT_DIM = 8  # ball position [3], velocity [3], estimated pivot height, estimated windings


@dataclasses.dataclass(frozen=True)
class TurnRules:
    turn_limit_s: float = 2.0
    miss_angle: float = math.radians(50.0)
    """How far past its half-plane the ball may go before an untouched turn is a miss."""
    release_steps: int = 3
    """Physics steps without contact after which a contact is over."""


@dataclasses.dataclass(frozen=True)
class TurnResult:
    outcome: str  # "hit", "wrong_direction" or "miss"
    min_distance: float  # paddle centre to ball centre, minus the ball's radius (m)
    jerk: float  # sum over joints of the integral of the desired jerk squared
    hit_own_base: bool
    duration_s: float


@dataclasses.dataclass(frozen=True)
class CourtSnapshot:
    """A court's state at one moment (:meth:`Court.snapshot`), to restore once."""

    physics: int  # pybullet's saved state, in the court's client
    python: tuple[dict[str, Any], dict[str, Any], Any]  # the court's, the sim's, the caller's


_COURT_STATE = ("players", "tick", "started", "ukf", "tracking", "_rng")
_SIM_STATE = ("rope", "drives")  # what TetherballWorld keeps beside pybullet


class FinishingStroke:
    """A stroke whose turn is over: it plays out without new camera estimates, so that a
    player that missed does not chase the ball into the other player's turn."""

    def __init__(self, stroke: TurnPlayer) -> None:
        self.stroke = stroke

    def desired(self, t: float, estimate: BallEstimate | None) -> tuple[np.ndarray, np.ndarray]:
        return self.stroke.desired(t, None)


def wound_rope(world: TetherballParams, windings: float, theta: float) -> RopeState:
    """A rope wound ``windings`` turns (> 0 counter-clockwise) at a swing of ``theta`` from the
    vertical: a helix of one slope, as a steady orbit lays it."""
    if windings == 0.0:
        return unwound_rope(world)
    depth = abs(windings) * math.tau
    arc = world.pole_radius * depth
    height = max(0.0, world.pole_height - arc / math.tan(theta))
    length = min(arc / math.sin(theta), world.rope_length - 2 * world.ball_radius)
    return RopeState(
        math.copysign(depth, windings), ((0.0, world.pole_height, 0.0), (depth, height, length))
    )


def rope_and_ball(
    world: TetherballParams, windings: float, theta: float, phi: float
) -> tuple[RopeState, np.ndarray]:
    """A rope wound about ``windings`` turns and a ball at about azimuth ``phi`` on its taut
    end, ``theta`` out from the vertical, consistent with each other: the wound angle is where
    the rope leaves the pole for that ball, so it is the whole number of turns nearest to
    ``windings`` plus what the ball's azimuth makes it."""
    r, tie = world.pole_radius, world.tie_azimuth
    if abs(windings) < 1e-9:
        rope = unwound_rope(world)
        tie_point = pivot_point(world, rope)
        direction = np.array(
            [math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), -math.cos(theta)]
        )
        return rope, tie_point + world.rope_length * direction
    sign = math.copysign(1.0, windings)
    rope = wound_rope(world, windings, theta)
    for _ in range(2):  # the free length sets the tangent point, which sets the wound angle
        reach = (world.rope_length - rope.wound_length) * math.sin(theta)
        alpha = phi - sign * math.atan2(reach, r)
        base = math.remainder(alpha - tie, math.tau)
        turns = [base + math.tau * k for k in range(-4, 5)]
        psi = min((c for c in turns if c * sign > 0), key=lambda c: abs(c - windings * math.tau))
        rope = wound_rope(world, psi / math.tau, theta)
    alpha = tie + rope.psi
    length = world.rope_length - rope.wound_length
    tangent = sign * np.array([-math.sin(alpha), math.cos(alpha)])
    pivot = pivot_point(world, rope)
    ball = pivot + length * np.concatenate([math.sin(theta) * tangent, [-math.cos(theta)]])
    return rope, ball


class Court:
    """One court with its camera. ``players[i]`` is arm i's current stroke (None: rest)."""

    def __init__(self, world: TetherballParams, rules: TurnRules | None = None) -> None:
        self.world = world
        self.rules = rules or TurnRules()
        self.sim = TetherballWorld(world)
        self.camera_every = max(1, int(round(1.0 / (world.camera_rate * world.time_step))))
        self.players: list[TurnPlayer | None] = [None, None]
        # Time is counted in steps since the last throw (exact, rather than summed floats): the
        # turns' clocks and the camera's frames fall on the same steps after every throw.
        self.tick = 0
        self.started = [0, 0]
        self.ukf: PivotUKF | None = None
        # Whether the camera's frames go through the UKF while a turn is played. A match needs
        # it (the next turn's context); a single turn of a DMP, which strokes open-loop, does
        # not, and the filter is most of a turn's cost (bench/tetherball_sim.py).
        self.tracking = True
        # Called after every physics step (e.g. to record a rally's frames); None: nothing.
        self.on_step: Callable[[Court], None] | None = None
        self._rng = np.random.default_rng(0)  # replaced by each throw's generator

    def close(self) -> None:
        self.sim.close()

    # -- rewinding -----------------------------------------------------------------------------
    def snapshot(self, extra: Any = None) -> CourtSnapshot:
        """Everything playing on changes: the bodies (pybullet's own state), the rope, the
        motors, the strokes in play, the clock, the filter and the camera's generator. ``extra``
        (a caller's own state) is copied in the same pass, so that a generator it shares with
        the court stays one generator after :meth:`restore`."""
        python = copy.deepcopy(
            (
                {k: getattr(self, k) for k in _COURT_STATE},
                {k: getattr(self.sim, k) for k in _SIM_STATE},
                extra,
            )
        )
        return CourtSnapshot(self.sim.save_physics(), python)

    def restore(self, snapshot: CourtSnapshot) -> Any:
        """Back to ``snapshot`` (once: its pybullet state is freed); returns its ``extra``."""
        self.sim.restore_physics(snapshot.physics)
        court, sim, extra = snapshot.python
        for key, value in court.items():
            setattr(self, key, value)
        for key, value in sim.items():
            setattr(self.sim, key, value)
        return extra

    # -- setting a scene -----------------------------------------------------------------------
    def throw(
        self,
        rng: np.random.Generator,
        toward: int,
        windings: float | None = None,
        settle_s: float = 0.2,
    ) -> None:
        """The referee's throw: the ball leaves the other player's side moving round the pole
        (counter-clockwise with probability 0.7 for player 0: as player 1 would hit it; the
        mirror for player 1), on a rope wound ``windings`` turns (random if None). Both arms
        rest; the camera watches for ``settle_s`` before the turn can start."""
        w = self.world
        self._rng = rng
        if windings is None:
            windings = float(rng.uniform(-1.2, 1.2))
        theta = math.radians(float(rng.uniform(45.0, 65.0)))
        away = 0.0 if toward == 0 else math.pi  # the other player's half-plane
        sense = 1.0 if rng.random() < 0.7 else -1.0
        if toward == 1:
            sense = -sense
        # From just before the other player's half-plane, as if it had just hit the ball.
        phi = away - sense * 0.5 + float(rng.uniform(-0.3, 0.3))
        rope, position = rope_and_ball(w, windings, theta, phi)
        length = w.rope_length - rope.wound_length
        speed = math.sqrt(9.81 * length * math.sin(theta) * math.tan(theta))
        speed *= float(rng.uniform(0.85, 1.1))
        azimuth = math.atan2(position[1], position[0])
        velocity = sense * speed * np.array([-math.sin(azimuth), math.cos(azimuth), 0.0])
        self.sim.set_ball(position, velocity, rope)
        for player in (0, 1):
            self.sim.set_arm(player, np.asarray(w.rest_posture))
            self.players[player] = None
        self.ukf = None
        self.tracking = True  # the turn's context needs the filter to have watched the throw
        self.tick = 0
        for _ in range(int(round(settle_s / w.time_step))):
            self.step()

    # -- stepping ------------------------------------------------------------------------------
    def step(self) -> tuple[list, BallEstimate | None]:
        """One physics step with both arms; a camera frame every ``camera_every`` steps."""
        desired: list[tuple[np.ndarray, np.ndarray] | None] = [None, None]
        estimate = None
        if self.tick % self.camera_every == 0 and (self.tracking or self.ukf is None):
            estimate = self._camera_frame()
        for player in (0, 1):
            current = self.players[player]
            if current is not None:
                t = (self.tick - self.started[player]) * self.world.time_step
                desired[player] = current.desired(t, estimate)
        contacts = self.sim.step(desired)
        self.tick += 1
        if self.on_step is not None:
            self.on_step(self)
        return contacts, estimate

    def wait(self, seconds: float) -> None:
        """Let ``seconds`` of the match pass (whole physics steps), the camera watching."""
        for _ in range(int(round(seconds / self.world.time_step))):
            self.step()

    def _camera_frame(self) -> BallEstimate:
        w = self.world
        position, _ = self.sim.ball_state()
        measured = position + w.camera_noise * self._rng.normal(size=3)
        if self.ukf is None:
            guess = w.pole_height - 0.1
            length = float(np.linalg.norm(measured - np.array([0.0, 0.0, guess])))
            # The camera has watched the match so far: it knows how far the rope is wound.
            self.ukf = PivotUKF(w, measured, guess, length, self.sim.rope.windings)
        else:
            self.ukf.update(measured)
        return self.estimate()

    def estimate(self) -> BallEstimate:
        assert self.ukf is not None, "the camera has not seen the ball yet"
        return BallEstimate(
            self.ukf.position, self.ukf.velocity, self.ukf.pivot_height, self.ukf.winding.angle
        )

    def context(self) -> np.ndarray:
        """The turn's context s: the ball's estimated position and velocity, the estimated
        pivot height (the paper's three) and the estimated windings (ours)."""
        assert self.ukf is not None, "the camera has not seen the ball yet"
        return np.concatenate(
            [
                self.ukf.position,
                self.ukf.velocity,
                [self.ukf.pivot_height, self.ukf.winding.windings],
            ]
        )

    # -- a turn --------------------------------------------------------------------------------
    def play_turn(self, player: int, stroke: TurnPlayer) -> TurnResult:
        """Run ``player``'s turn with ``stroke`` until it is judged."""
        w, rules = self.world, self.rules
        self.players[player] = stroke
        self.started[player] = self.tick
        side = -1.0 if player == 0 else 1.0
        plane_azimuth = 0.0 if player == 1 else math.pi
        min_distance = math.inf
        touched, released, hit_base = False, 0, False
        previous_qd: np.ndarray | None = None
        previous_qdd: np.ndarray | None = None
        jerk = 0.0
        dt = w.time_step
        limit = int(round(rules.turn_limit_s / dt))
        steps = 0
        crossed = False  # whether the ball has come to the player's half-plane
        outcome = "miss"
        while steps < limit:
            contacts, _ = self.step()
            steps += 1
            t = steps * dt
            _, qd_des = stroke.desired(t, None)
            if previous_qd is not None:
                qdd = (qd_des - previous_qd) / dt
                if previous_qdd is not None:
                    jerk += float(np.sum(((qdd - previous_qdd) / dt) ** 2)) * dt
                previous_qdd = qdd
            previous_qd = qd_des
            position, velocity = self.sim.ball_state()
            paddle = self.sim.paddle_centre(player)
            gap = float(np.linalg.norm(paddle - position)) - w.ball_radius
            min_distance = min(min_distance, gap)
            hit_base = hit_base or self.sim.arm_hits_pedestal(player)
            mine = any(c.player == player and c.part != "pedestal" for c in contacts)
            if mine:
                touched, released = True, 0
                continue
            if touched:
                released += 1
                if released >= rules.release_steps:
                    way = goes_players_way(position, velocity, player)
                    outcome = "hit" if way else "wrong_direction"
                    break
                continue
            # Untouched: has the ball gone past the player's half-plane by miss_angle?
            azimuth = math.atan2(position[1], position[0])
            offset = math.remainder(azimuth - plane_azimuth, math.tau)
            crossed = crossed or (position[0] * side > 0 and abs(offset) < 0.2)
            if crossed and abs(offset) > rules.miss_angle:
                break
            if free_length(w, self.sim.rope) < 0.2 * w.rope_length:
                break  # wound up: nobody can reach it any more
        # The stroke plays on (the arm returns to rest) but no longer reacts to the ball.
        self.players[player] = FinishingStroke(stroke)
        return TurnResult(outcome, max(0.0, min_distance), jerk, hit_base, steps * dt)
