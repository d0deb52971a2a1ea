"""Full two-player tetherball matches (the paper's Section V-F and Table I).

A match starts with the referee throwing the ball at a random player on an unwound rope. The
players then take turns: every turn, hit or not, hands the ball to the other player. A hit
winds it in the hitter's direction. A miss (or a hit the wrong way) lets it wind once more in
the direction the opponent sent it, which scores a point for the opponent: the paper's score is
"how often the ball winds around the pole for each player, i.e., the number of misses of the
opponent". After a point the ball comes round to the player who scored it, along that player's
own way: if it passes that player untouched it goes on winding the player's own way, as a hit
would send it, and scores for nobody; touched and turned back, it scores for the opponent.

The match ends when neither player can hit the ball any more: the rope is wound so short that
the ball's orbit is out of reach, the ball has all but stopped, or after ``max_turns``. The
winner has the higher score; a tie goes to the player in whose direction the rope is wound, as
in tetherball; otherwise it is a draw.

A player is a :class:`Side`: how it makes a stroke for a turn from that turn's context. The
learned player was trained as player 0 (at x < 0, winding clockwise); on player 1's side it
sees the court mirrored through x = 0, which turns clockwise into counter-clockwise and
negates its arm's yaw (:func:`mirror_context`, :func:`mirror_theta`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from shared.tasks.tetherball.court import Court
from shared.tasks.tetherball.players import (
    AnalyticalPlayer,
    AnalyticalSettings,
    DMPStroke,
    TurnPlayer,
)
from shared.tasks.tetherball.rope import free_length
from shared.tasks.tetherball.world import goes_players_way

# obs/context -> theta, for the side it was trained on (player 0)
ThetaPolicy = Callable[[np.ndarray], np.ndarray]


@dataclasses.dataclass(frozen=True)
class MatchRules:
    max_turns: int = 40
    min_free_length: float = 0.45
    """m of free rope below which the orbit is out of both arms' reach."""
    min_speed: float = 0.5
    """m/s: a slower ball at a turn's start has stopped winding."""


@dataclasses.dataclass(frozen=True)
class MatchResult:
    hits: tuple[int, int]
    turns: tuple[int, int]
    score: tuple[int, int]
    winner: int | None  # None: a draw
    windings: float
    ended_by: str  # "wound_up", "stopped" or "max_turns"
    turn_log: tuple[tuple[int, str, float, bool, float], ...] = ()
    """Per turn: the player, the turn's outcome (``hit``, ``wrong_direction`` or ``miss``), the
    ball's speed when it read its context, whether the ball was then going round the pole the
    player's own hitting way (it comes round after the other player missed, or the referee
    threw it that way, as it does 30% of the time) rather than against it (the other player's
    return, most throws), and the ball's speed when the turn was judged (for a hit: as it left
    the paddle)."""


SPEED_BANDS = (0.0, 2.0, 3.0, math.inf)
"""m/s: where :func:`match_table` splits each player's hit rate by the ball's speed."""


def mirror_context(context: np.ndarray) -> np.ndarray:
    """Player 1's context as player 0 would see it: x and x' negated, windings negated."""
    mirrored = np.array(context, np.float64, copy=True)
    mirrored[[0, 3, 7]] *= -1.0
    return mirrored


def mirror_theta(theta: np.ndarray, n_basis: int) -> np.ndarray:
    """A stroke of player 0 made by player 1: the yaw joint's weights negated (the rest
    posture's yaw is 0, so the DMP's yaw trajectory is negated with them); a tempo, theta's
    last entry, is the same on both sides."""
    mirrored = np.array(theta, np.float64, copy=True)
    mirrored[:n_basis] *= -1.0
    return mirrored


class Side:
    """A player in a match. ``context_delay_s``: how long after its turn starts it reads the
    context and strokes (the learned player's env argument of that name)."""

    name: str
    context_delay_s: float = 0.0

    def stroke(self, court: Court, player: int, context: np.ndarray) -> TurnPlayer:
        raise NotImplementedError


class AnalyticalSide(Side):
    def __init__(
        self, name: str = "analytical", settings: AnalyticalSettings | None = None
    ) -> None:
        self.name, self.settings = name, settings

    def stroke(self, court: Court, player: int, context: np.ndarray) -> TurnPlayer:
        return AnalyticalPlayer(court.world, player, self.settings)


class LearnedSide(Side):
    """``observe`` maps player 0's court context to what the policy was trained on (the env's
    :meth:`~.env.TetherballEnv.observe`: its frame, clipped to its observation box, as in
    training); None passes it on as it is."""

    def __init__(
        self,
        name: str,
        policy: ThetaPolicy,
        dmp_stroke: DMPStroke,
        context_delay_s: float = 0.0,
        observe: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self.name, self.policy, self.dmp_stroke = name, policy, dmp_stroke
        self.context_delay_s = float(context_delay_s)
        self.observe = observe

    def stroke(self, court: Court, player: int, context: np.ndarray) -> TurnPlayer:
        seen = context if player == 0 else mirror_context(context)
        if self.observe is not None:
            seen = self.observe(seen)
        theta = np.asarray(self.policy(seen), np.float64)
        if player == 1:
            theta = mirror_theta(theta, self.dmp_stroke.dmp.n_basis)
        return self.dmp_stroke.player(court.world, theta)


def scores_for_opponent(outcome: str, along: bool) -> bool:
    """Whether a turn that did not hit scores for the other player: not where the ball came
    round along the player's own way (after the other player's miss) and went past untouched,
    winding on the player's way. (Before 2026-12-22 every such turn scored for the other
    player, so a miss of one player was mostly paid back by the other's next turn.)"""
    return outcome != "hit" and not (along and outcome == "miss")


def match_over(court: Court, rules: MatchRules) -> str | None:
    """Why a match on ``court`` cannot go on (``wound_up`` or ``stopped``), or None."""
    if free_length(court.world, court.sim.rope) < rules.min_free_length:
        return "wound_up"
    if float(np.linalg.norm(court.sim.ball_state()[1])) < rules.min_speed:
        return "stopped"
    return None


def play_match(
    court: Court,
    sides: tuple[Side, Side],
    rng: np.random.Generator,
    rules: MatchRules | None = None,
) -> MatchResult:
    """One match between ``sides[0]`` (player 0) and ``sides[1]`` on ``court``."""
    rules = rules or MatchRules()
    active = int(rng.integers(2))
    court.throw(rng, toward=active, windings=0.0)
    hits, turns, score = [0, 0], [0, 0], [0, 0]
    log: list[tuple[int, str, float, bool, float]] = []
    ended_by = "max_turns"
    for _ in range(rules.max_turns):
        over = match_over(court, rules)
        if over is not None:
            ended_by = over
            break
        court.wait(sides[active].context_delay_s)
        context = court.context()
        position, velocity = court.sim.ball_state()
        speed = float(np.linalg.norm(velocity))
        along = goes_players_way(position, velocity, active)
        result = court.play_turn(active, sides[active].stroke(court, active, context))
        turns[active] += 1
        leaving = float(np.linalg.norm(court.sim.ball_state()[1]))
        log.append((active, result.outcome, speed, along, leaving))
        if result.outcome == "hit":
            hits[active] += 1
        elif scores_for_opponent(result.outcome, along):
            score[1 - active] += 1
        active = 1 - active
    windings = court.sim.rope.windings
    if score[0] != score[1]:
        winner: int | None = int(score[1] > score[0])
    elif abs(windings) > 0.25:
        winner = 0 if windings < 0 else 1  # player 0 winds clockwise
    else:
        winner = None
    return MatchResult(
        (hits[0], hits[1]),
        (turns[0], turns[1]),
        (score[0], score[1]),
        winner,
        windings,
        ended_by,
        tuple(log),
    )


def _band_label(low: float, high: float) -> str:
    if math.isinf(high):
        return f">= {low:g} m/s"
    return f"< {high:g} m/s" if low == 0.0 else f"{low:g}-{high:g} m/s"


def match_table(sides: tuple[Side, Side], results: list[tuple[MatchResult, bool]]) -> list[dict]:
    """Table I's rows, one per side: hit rate, matches won, total score, and the hit rate by
    the ball's speed at the turn's context (``by_speed``: band -> [hits, turns], the bands of
    :data:`SPEED_BANDS`) and by the way it came (``by_incoming``: against the player's hitting
    way, or along it, as :attr:`MatchResult.turn_log` says). ``results`` pairs each match
    with whether the sides were swapped (sides[0] played as player 1). Every row also has the
    matches' endings, the same in both (``matches_drawn``, ``ended_by``: how many ended
    ``wound_up``, ``stopped`` or at ``max_turns``), and ``stopped_after_own_hit``: in how many
    the side's own hit left the ball too slow to go on (the match's last turn was its hit);
    ``hit_speed_median``: the median speed of the ball as it left the side's hits (m/s);
    ``along_passed_untouched``: how many balls coming along its way went past it untouched,
    scoring for nobody (:func:`scores_for_opponent`)."""
    rows = []
    ended_by = {why: 0 for why in ("wound_up", "stopped", "max_turns")}
    for result, _ in results:
        ended_by[result.ended_by] += 1
    drawn = sum(result.winner is None for result, _ in results)
    bands = [
        (lo, hi, _band_label(lo, hi))
        for lo, hi in zip(SPEED_BANDS[:-1], SPEED_BANDS[1:], strict=True)
    ]
    for index, side in enumerate(sides):
        hits = turns = won = score = stopped_after_own_hit = passed = 0
        hit_speeds: list[float] = []
        by_speed = {label: [0, 0] for _, _, label in bands}
        by_incoming = {"against the hitting way": [0, 0], "along it": [0, 0]}
        for result, swapped in results:
            player = index ^ int(swapped)
            hits += result.hits[player]
            turns += result.turns[player]
            score += result.score[player]
            won += result.winner == player
            last = result.turn_log[-1] if result.turn_log else None
            stopped_after_own_hit += (
                result.ended_by == "stopped"
                and last is not None
                and last[0] == player
                and last[1] == "hit"
            )
            for who, outcome, speed, along, leaving in result.turn_log:
                if who != player:
                    continue
                hit = outcome == "hit"
                passed += not hit and not scores_for_opponent(outcome, along)
                if hit:
                    hit_speeds.append(leaving)
                band = next(label for lo, hi, label in bands if lo <= speed < hi)
                for cell in (
                    by_speed[band],
                    by_incoming["along it" if along else "against the hitting way"],
                ):
                    cell[0] += int(hit)
                    cell[1] += 1
        rows.append(
            {
                "policy": side.name,
                "hit_rate": hits / turns if turns else math.nan,
                "matches_won": won,
                "score": score,
                "matches": len(results),
                "turns": turns,
                "hits": hits,
                "by_speed": by_speed,
                "by_incoming": by_incoming,
                "matches_drawn": drawn,
                "ended_by": dict(ended_by),
                "stopped_after_own_hit": stopped_after_own_hit,
                "along_passed_untouched": passed,
                "hit_speed_median": (float(np.median(hit_speeds)) if hit_speeds else math.nan),
            }
        )
    return rows


def play_matches(
    court: Court, sides: tuple[Side, Side], matches: int, seed: int, rules: MatchRules | None = None
) -> list[dict]:
    """``matches`` seeded matches, the sides swapping court sides every match."""
    return match_table(sides, play_match_results(court, sides, matches, seed, rules))


def play_match_results(
    court: Court, sides: tuple[Side, Side], matches: int, seed: int, rules: MatchRules | None = None
) -> list[tuple[MatchResult, bool]]:
    """Each seeded match (match ``i`` on ``seed + i``) and whether the sides were swapped in it
    (they swap every match)."""
    results = []
    for i in range(matches):
        swapped = bool(i % 2)
        order = (sides[1], sides[0]) if swapped else sides
        results.append((play_match(court, order, np.random.default_rng(seed + i), rules), swapped))
    return results


def match_outcomes(results: list[tuple[MatchResult, bool]], side: int) -> list[int]:
    """Per match, for ``sides[side]``: +1 won, 0 drawn, -1 lost."""
    outcomes = []
    for result, swapped in results:
        player = side ^ int(swapped)
        outcomes.append(0 if result.winner is None else (1 if result.winner == player else -1))
    return outcomes
