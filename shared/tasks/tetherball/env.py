"""``zenrl/Tetherball-v0``: one player's turn at robot tetherball (Parisi et al., IROS 2015).

A contextual episodic task, as the paper formulates it (Section IV): the observation is the
turn's context s, the action the DMP parameters theta of the whole stroke, and the one step's
reward the turn's return R(tau, s) = p1 + p2 + p3 + p4. The env is a thin shell over
:class:`~shared.tasks.tetherball.court.Court`.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from shared.tasks.tetherball.context import (
    CONTEXT_FEATURES,
    CONTEXT_FRAMES,
    CONTEXT_HIGH,
    CONTEXT_LOW,
    CYLINDRICAL_HIGH,
    CYLINDRICAL_LOW,
    FAST_BALL,
    KIND_SPEED_EDGES,
    SLOW_BALL,
    TURN_KINDS,
    RewardWeights,
    context_by_kind,
    cylindrical_context,
    kind_of_turn,
    turn_return,
)
from shared.tasks.tetherball.court import CONTEXT_DIM, Court, TurnResult
from shared.tasks.tetherball.dmp import DMPParams
from shared.tasks.tetherball.match import MatchRules, match_over
from shared.tasks.tetherball.params import TetherballParams, tetherball_params
from shared.tasks.tetherball.players import (
    TEMPO_LIMIT,
    AnalyticalPlayer,
    AnalyticalSettings,
    DMPStroke,
)

# The context helpers are imported from here too.
__all__ = [
    "CONTEXT_FEATURES",
    "CONTEXT_FRAMES",
    "CONTEXT_HIGH",
    "CONTEXT_LOW",
    "CYLINDRICAL_HIGH",
    "CYLINDRICAL_LOW",
    "FAST_BALL",
    "KIND_SPEED_EDGES",
    "RewardWeights",
    "SLOW_BALL",
    "TURN_KINDS",
    "context_by_kind",
    "cylindrical_context",
    "kind_of_turn",
    "turn_return",
    "ENV_ID",
    "MATCH_PREFIX_TURNS",
    "MATCH_RETHROWS",
    "OPENINGS",
    "THETA_LIMIT",
    "TetherballEnv",
]

ENV_ID = "zenrl/Tetherball-v0"
OPENINGS = ("opponent", "throw", "match", "rally")  # how a turn is set up (Starting State)
MATCH_PREFIX_TURNS = 6  # opening="match": up to this many turns are played before the env's
MATCH_RETHROWS = 50  # ... and a match that ends first is thrown again, this many times at most
THETA_LIMIT = 200.0  # |theta| bound of the action box: forcing terms of up to 200 rad/s^2


class TetherballEnv(gym.Env):
    """One turn of player 0 (the arm at x < 0, which winds the ball clockwise).

    ## Description
    A pole, a ball on a rope tied to its top, two series-elastic 4-DoF arms facing each other
    across it (:mod:`.params` has every dimension). A turn starts when the other player hit
    the ball (here: the referee's throw from the other side, :meth:`Court.throw`) and ends when
    it is judged: ``hit`` (the ball winds clockwise after the contact), ``wrong_direction`` or
    ``miss`` (:mod:`.court`). The rope winds and unwinds around the pole physically
    (:mod:`.rope`), shortening the free length and lowering the pivot.

    ## Action Space
    ``Box(-200, 200, (4 n_basis,))``: the weights theta of one DMP per joint (yaw, shoulder,
    elbow, wrist; joint after joint), eq. 7 with the paper's constants. The stroke runs from
    the rest posture back to it over ``stroke_s``; the world's PD controller with gravity
    compensation follows it through the series-elastic drive. With ``tempo`` one last entry,
    log tau in [-log 2, log 2], sets the stroke's execution speed (:class:`~.players.DMPStroke`).

    ## Observation Space
    ``Box(8)`` float32, the turn's context from the ceiling camera (30 Hz, 1 cm noise) and its
    UKF: the ball's estimated position (m) and velocity (m/s), the estimated pivot height h
    (the paper's s = (b0, b0', h0)), and the estimated windings (signed turns, > 0
    counter-clockwise; ours: the sense of winding matters to where the ball goes).
    ``context_features="by_kind"`` makes it ``Box(27)``, and "by_kind_fine" ``Box(36)``: the
    same eight and a constant, once per kind of turn (see Arguments).

    ## Rewards
    One step, R = p1 + p2 + p3 + p4 (:class:`RewardWeights`): the paddle's closest approach to
    the ball, the desired trajectory's jerk, -1 for a miss or the wrong direction, -0.5 for
    striking the own pedestal. ``info`` has each term. Ours, beyond the paper, off by default:
    ``reward={"opponent_miss": k5}`` adds p5 = +k5 when the turn hit and player 1 then
    missed the return, which the step then plays (``info["opponent_outcome"]``).

    ## Starting State
    As in a match (``opening="opponent"``): the referee throws the ball to the other player
    (player 1, the analytical player), on a rope wound uniformly between -1.2 and 1.2 turns,
    swinging 45-65 degrees out at 0.85-1.1 times the speed of a steady orbit, the camera
    watching 0.2 s; that player's turn is played (hit or miss), and this turn starts where it
    ended, the ball on its way to player 0. ``opening="throw"``: the referee throws straight to
    player 0 instead (from just before the other player's half-plane, 70% counter-clockwise).
    ``opening="match"``: a match's start, as Table I plays them: the referee throws to a random
    player on an unwound rope, the analytical player plays both sides for up to
    ``MATCH_PREFIX_TURNS`` turns (a random number, ending with player 1's), and this turn
    starts where the last one ended (``windings`` is ignored; a match that ends first is
    thrown again). ``opening="rally"``: the turns of matches this env's own strokes play:
    each step also plays player 1's return (the analytical player's turn;
    ``info["opponent_outcome"]``), the next reset continues the match from there, and a match
    that is over starts a new one as Table I's do. The
    contexts then come from the matches the learned player itself plays, but a turn depends on
    the steps before it, not on the reset's seed alone (gymnasium's check_env, which expects
    that, fails on this opening; the camera's noise keeps the generator of the match's
    throw): evaluate on another opening. ``windings`` is ignored.

    ## Episode End
    Terminated after the one step (the turn); never truncated.

    ## Arguments
    ``world`` (:class:`~.params.TetherballParams` or a dict of its fields), ``n_basis`` (4),
    ``stroke_s`` (1.5), ``windings`` (None: random; a number fixes the throw's winding),
    ``opening`` ("opponent", "throw", "match" or "rally"), ``reward`` (a dict of
    :class:`RewardWeights` fields),
    ``context_delay_s`` (0.0): how long after its turn starts the learned player reads its
    context and starts its stroke, the arm at rest until then. Right after a hit the filter's
    velocity is far off (it has seen at most one frame of the new flight); a few frames later
    it is not. The analytical player, which replans throughout, starts at once.
    ``tempo`` (False): the action's last entry is the stroke's log tau (see Action Space).
    ``context_frame`` ("cartesian"): "cylindrical" gives the same context about the pole
    (:func:`cylindrical_context`): the angle still to go to player 0's half-plane, radius,
    height, radial, tangential and vertical velocity, then h and the windings.
    ``context_features`` ("plain"): "by_kind" gives the context (in its frame) and a constant
    once per kind of turn (:data:`TURN_KINDS`, :func:`kind_of_turn`), zero in the other kinds'
    blocks: 27 entries, and a linear policy over them is a separate linear map per kind.
    "by_kind_fine" splits the returns slower than 3 m/s at 2 m/s: four kinds, 36 entries.

    The analytical player plays through the same env after :meth:`use_analytical_player`: it
    then ignores the action and strokes closed-loop from the camera's estimates.

    ## Version History
    * v0: initial version, after Sections II-IV of the paper.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        world: TetherballParams | Mapping[str, Any] | None = None,
        n_basis: int = 4,
        stroke_s: float = 1.5,
        windings: float | None = None,
        opening: str = "opponent",
        reward: Mapping[str, float] | None = None,
        context_delay_s: float = 0.0,
        tempo: bool = False,
        context_frame: str = "cartesian",
        context_features: str = "plain",
        render_mode: str | None = None,
    ) -> None:
        self.world = tetherball_params(world)
        if not (math.isfinite(context_delay_s) and 0.0 <= context_delay_s <= 0.5):
            raise ValueError(f"context_delay_s must lie in [0, 0.5] s, got {context_delay_s!r}")
        self.context_delay_s = float(context_delay_s)
        self.dmp = DMPParams(n_basis=int(n_basis), duration_s=float(stroke_s))
        self.stroke = DMPStroke(self.dmp, tempo=bool(tempo))
        self.windings = None if windings is None else float(windings)
        if opening not in OPENINGS:
            raise ValueError(f"opening must be one of {OPENINGS}, got {opening!r}")
        self.opening = opening
        self.reward_weights = RewardWeights(**dict(reward or {}))
        self.render_mode = render_mode
        high = np.full(self.stroke.size, THETA_LIMIT, np.float32)
        if self.stroke.tempo:
            high[-1] = TEMPO_LIMIT
        self._theta_high = high.astype(np.float64)
        self.action_space = spaces.Box(-high, high, dtype=np.float32)
        if context_frame not in CONTEXT_FRAMES:
            raise ValueError(
                f"context_frame must be one of {CONTEXT_FRAMES}, got {context_frame!r}"
            )
        self.context_frame = context_frame
        if context_features not in CONTEXT_FEATURES:
            raise ValueError(
                f"context_features must be one of {CONTEXT_FEATURES}, got {context_features!r}"
            )
        self.context_features = context_features
        low, high = (
            (CONTEXT_LOW, CONTEXT_HIGH)
            if context_frame == "cartesian"
            else (CYLINDRICAL_LOW, CYLINDRICAL_HIGH)
        )
        self._context_box = spaces.Box(low, high, (CONTEXT_DIM,), np.float32)
        if context_features != "plain":
            kinds = len(TURN_KINDS[context_features])
            low = np.tile(np.r_[np.minimum(low, 0.0), 0.0], kinds).astype(np.float32)
            high = np.tile(np.r_[np.maximum(high, 0.0), 1.0], kinds).astype(np.float32)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.court = Court(self.world)
        self._analytical: AnalyticalSettings | None = None
        self._opponent_settings = AnalyticalSettings()
        self._rules = MatchRules()  # when the matches of the "match" and "rally" openings end
        self._rally_turns = 0  # opening="rally": turns of the current match; 0 = start one
        self._context: np.ndarray | None = None
        self._returned: TurnResult | None = None  # player 1's return of the last turn

    def use_analytical_player(self, settings: AnalyticalSettings | None = None) -> None:
        """From now on the analytical player takes player 0's turns (the action is ignored)."""
        self._analytical = settings or AnalyticalSettings()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        windings = (options or {}).get("windings", self.windings)
        if self.opening == "opponent":
            # As in a match: the referee throws to the other player, whose turn (hit or miss)
            # hands the ball over; this turn starts where that one ended.
            self.court.throw(self.np_random, toward=1, windings=windings)
            self._opponent_turn(1)
        elif self.opening == "match":
            self._match_prefix()
        elif self.opening == "rally":
            if self._context is not None:  # reset twice: the last turn was never played
                self._rally_turns = 0
            self._rally()
        else:
            self.court.throw(self.np_random, toward=0, windings=windings)
        if self._analytical is None:  # the learned player reads its context this much later
            self.court.wait(self.context_delay_s)
        self._context = self._observation()
        return self._context.copy(), {"windings": self.court.sim.rope.windings}

    def _opponent_turn(self, player: int) -> TurnResult:
        """A turn of the analytical player, on ``player``'s side, that sets up this env's."""
        return self.court.play_turn(
            player, AnalyticalPlayer(self.world, player, self._opponent_settings)
        )

    def _match_prefix(self) -> None:
        """The start of a match on an unwound rope, the analytical player on both sides, for a
        random number of turns up to one of player 0's; a match that ends first is thrown
        again."""
        rng, rules = self.np_random, self._rules
        for _ in range(MATCH_RETHROWS):
            active = int(rng.integers(2))
            self.court.throw(rng, toward=active, windings=0.0)
            before = int(rng.integers(MATCH_PREFIX_TURNS + 1))
            played = 0
            while (played < before or active != 0) and match_over(self.court, rules) is None:
                self._opponent_turn(active)
                active, played = 1 - active, played + 1
            if active == 0 and match_over(self.court, rules) is None:
                return
        raise RuntimeError(f"no match lasted to player 0's turn in {MATCH_RETHROWS} throws")

    def _rally(self) -> None:
        """The next turn of the match this env's own strokes play: it starts where player 1's
        return of the last step's ball ended (:meth:`play_turn` played it); a match that is
        over, or no step since the last reset, starts a new one (a throw on an unwound rope at
        a random player, player 1's turn first if it was thrown at)."""
        rules, court = self._rules, self.court
        if (
            self._rally_turns
            and self._rally_turns < rules.max_turns
            and match_over(court, rules) is None
        ):
            return
        rng = self.np_random
        for _ in range(MATCH_RETHROWS):
            toward = int(rng.integers(2))
            court.throw(rng, toward=toward, windings=0.0)
            self._rally_turns = 0
            if toward == 1:
                self._opponent_turn(1)
                self._rally_turns = 1
            if match_over(court, rules) is None:
                return
        raise RuntimeError(f"no match lasted to player 0's turn in {MATCH_RETHROWS} throws")

    def _observation(self) -> np.ndarray:
        return self.observe(self.court.context())

    def observe(self, context: np.ndarray) -> np.ndarray:
        """Player 0's observation of a court context (:meth:`Court.context`, Cartesian): in
        the env's ``context_frame``, clipped to the observation space. Matches call it too, so
        that the learned player sees a match turn as it saw its training turns."""
        edges = KIND_SPEED_EDGES.get(self.context_features)
        kind = kind_of_turn(context, edges) if edges is not None else 0
        if self.context_frame == "cylindrical":
            context = cylindrical_context(context)
        box = self._context_box
        context = np.clip(context, box.low, box.high)
        if edges is not None:
            context = context_by_kind(context, kind, len(TURN_KINDS[self.context_features]))
        return np.asarray(context, np.float32)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._context is None:
            raise RuntimeError("step() before reset()")
        theta = np.asarray(action, np.float64).reshape(-1)
        if theta.shape != self.action_space.shape or not np.all(np.isfinite(theta)):
            raise ValueError(
                f"action must be {self.action_space.shape} finite values, got {np.shape(action)}"
            )
        theta = np.clip(theta, -self._theta_high, self._theta_high)
        if self._analytical is not None:
            stroke: Any = AnalyticalPlayer(self.world, 0, self._analytical)
        else:
            stroke = self.stroke.player(self.world, theta)
            # An open-loop stroke needs no estimates, unless the return after it does.
            self.court.tracking = self._plays_return
        result = self.play_turn(stroke)
        reward, terms = turn_return(result, self.reward_weights, self._returned)
        obs = self._observation()  # the filter's last estimate; the episode is over
        info = {
            "outcome": result.outcome,
            "min_distance": result.min_distance,
            "jerk": result.jerk,
            "hit_own_base": result.hit_own_base,
            "turn_s": result.duration_s,
            "windings": self.court.sim.rope.windings,
            **terms,
        }
        if self._returned is not None:
            info["opponent_outcome"] = self._returned.outcome
        return obs, reward, True, False, info

    @property
    def _plays_return(self) -> bool:
        """Whether a turn is followed by player 1's return: in a rally (the match's next
        turn, which the next reset starts from) and wherever the reward's p5 needs it."""
        return self.opening == "rally" or bool(self.reward_weights.opponent_miss)

    def play_turn(self, stroke: Any) -> TurnResult:
        """Player 0's turn with any stroke (``step`` plays the DMP or the analytical player's;
        demonstrations record the analytical player's), then player 1's return where
        :attr:`_plays_return` (unless the turn ended the match). The episode is then over."""
        if self._context is None:
            raise RuntimeError("a turn before reset()")
        self._context = None
        result = self.court.play_turn(0, stroke)
        rally = self.opening == "rally"  # the next reset continues this match
        self._rally_turns += rally
        self._returned = None
        if self._plays_return and match_over(self.court, self._rules) is None:
            self._returned = self._opponent_turn(1)
            self._rally_turns += rally
        return result

    @contextlib.contextmanager
    def rewinding(self) -> Iterator[None]:
        """What is played inside ``with env.rewinding():`` is undone at its end: the court, the
        generator and the rally's turn are as they were (a demonstration in the turn the
        learned player is about to play, say)."""
        snapshot = self.court.snapshot((self._np_random, self._rally_turns, self._context))
        try:
            yield
        finally:
            self._np_random, self._rally_turns, self._context = self.court.restore(snapshot)

    def close(self) -> None:
        self.court.close()
