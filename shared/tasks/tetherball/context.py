"""The tetherball env's context and reward: the context's frames and features by kind of turn,
and the paper's turn return R(tau, s) = p1 + p2 + p3 + p4 (Section IV) with its weights."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from shared.tasks.tetherball.court import TurnResult
from shared.tasks.tetherball.match import SPEED_BANDS
from shared.tasks.tetherball.world import goes_players_way

CONTEXT_LOW = np.array([-2.0, -2.0, -1.0, -15.0, -15.0, -15.0, -1.0, -10.0], np.float32)
CONTEXT_HIGH = np.array([2.0, 2.0, 3.0, 15.0, 15.0, 15.0, 3.0, 10.0], np.float32)
# context_frame="cylindrical": the angle still to go to player 0's half-plane, radius, height,
# radial, tangential and vertical velocity, pivot height, windings (cylindrical_context).
CYLINDRICAL_LOW = np.array([0.0, 0.0, -1.0, -15.0, -15.0, -15.0, -1.0, -10.0], np.float32)
CYLINDRICAL_HIGH = np.array([math.tau, 2.0, 3.0, 15.0, 15.0, 15.0, 3.0, 10.0], np.float32)
CONTEXT_FRAMES = ("cartesian", "cylindrical")
# context_features="by_kind" (or "by_kind_fine"): the context once per kind of turn, zero for
# the other kinds, with each kind's indicator: a linear policy over them is one linear map per
# kind (kind_of_turn). A kind is the ball coming round along the player's hitting way, or
# against it in one speed band; the bands' edges are those of the match tables.
FAST_BALL = SPEED_BANDS[-2]  # m/s: 3
SLOW_BALL = SPEED_BANDS[-3]  # m/s: 2
KIND_SPEED_EDGES = {"by_kind": (FAST_BALL,), "by_kind_fine": (SLOW_BALL, FAST_BALL)}
TURN_KINDS = {
    "by_kind": ("along", "against, < 3 m/s", "against, >= 3 m/s"),
    "by_kind_fine": ("along", "against, < 2 m/s", "against, 2-3 m/s", "against, >= 3 m/s"),
}
CONTEXT_FEATURES = ("plain", *KIND_SPEED_EDGES)


def kind_of_turn(context: np.ndarray, speed_edges: tuple[float, ...] = (FAST_BALL,)) -> int:
    """Which kind of turn player 0's is, from its Cartesian context (the index into
    :data:`TURN_KINDS`): the ball comes round along player 0's hitting way (after the other
    player missed: the stroke must push it on), or against it (a return: the stroke turns it
    back), in the speed band between ``speed_edges``. The strokes these need differ more than
    a linear map of the context can bend."""
    if goes_players_way(context[:3], context[3:6], 0):
        return 0
    speed = float(np.linalg.norm(context[3:6]))
    return 1 + sum(speed >= edge for edge in speed_edges)


def context_by_kind(context: np.ndarray, kind: int, kinds: int) -> np.ndarray:
    """[s 1] in the block of ``kind``, zeros in the other ``kinds - 1``: 9 entries per kind."""
    block = np.concatenate([np.asarray(context, np.float64), [1.0]])
    out = np.zeros(kinds * len(block))
    out[kind * len(block) : (kind + 1) * len(block)] = block
    return out


def cylindrical_context(context: np.ndarray) -> np.ndarray:
    """Player 0's context in cylindrical coordinates about the pole: the same numbers, in the
    frame the ball's orbit is simple in. The angle is counter-clockwise from the ball to player
    0's half-plane (azimuth pi), the way the other player's hits send it; the tangential
    velocity is counter-clockwise positive. The hope was that where and when the ball meets
    the half-plane is closer to linear in these than in x, y and their rates; in our studies a
    linear policy over them does no better (docs/results/tetherball.md, "Studies")."""
    x, y, z, vx, vy, vz, h, windings = (float(v) for v in context)
    r = math.hypot(x, y)
    azimuth = math.atan2(y, x)
    to_go = (math.pi - azimuth) % math.tau
    c, s = (x / r, y / r) if r > 1e-9 else (1.0, 0.0)
    return np.array([to_go, r, z, c * vx + s * vy, c * vy - s * vx, vz, h, windings])


@dataclasses.dataclass(frozen=True)
class RewardWeights:
    """The scales k1..k4 of the paper's four reward terms (it gives no numbers)."""

    distance: float = 1.0
    """k1: p1 = -k1 (1 - exp(-(d / distance_scale)^2)), d the paddle's closest approach."""
    distance_scale: float = 0.1
    """m: the approach at which p1 has reached 63% of its worst."""
    jerk: float = 1e-7
    """k2: p2 = -k2 J, J the desired trajectory's integrated squared jerk: a regulariser. (At
    2e-6 the jerk of exploration noise dominated the return, and REPS learned smoothness
    instead of hitting.)"""
    miss: float = 1.0
    """k3: p3 = -k3 for a miss or a hit in the wrong direction."""
    own_base: float = 0.5
    """k4: p4 = -k4 when the arm strikes its own pedestal."""
    opponent_miss: float = 0.0
    """k5 (ours, beyond the paper): p5 = +k5 when this turn hit and the other player then
    missed the return (a point in the match: its score is the opponent's misses). The step
    plays that return to know it. 0, the default, is the paper's reward."""


def turn_return(
    result: TurnResult, weights: RewardWeights, returned: TurnResult | None = None
) -> tuple[float, dict[str, float]]:
    """R(tau, s) = p1 + p2 + p3 + p4 of one turn, and its terms; with ``weights.opponent_miss``
    also p5, from ``returned``, the other player's turn after it (None: not played, as when
    the match was over)."""
    terms = {
        "p1_distance": -weights.distance
        * (1.0 - math.exp(-((result.min_distance / weights.distance_scale) ** 2))),
        "p2_jerk": -weights.jerk * result.jerk,
        "p3_miss": -weights.miss if result.outcome != "hit" else 0.0,
        "p4_own_base": -weights.own_base if result.hit_own_base else 0.0,
    }
    if weights.opponent_miss:
        point = result.outcome == "hit" and returned is not None and returned.outcome != "hit"
        terms["p5_opponent_miss"] = weights.opponent_miss if point else 0.0
    return float(sum(terms.values())), terms
