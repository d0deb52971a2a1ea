"""Two-arm robot tetherball (reps-tetherball paper): ``zenrl/Tetherball-v0`` and its players.

The learned player is a ``reps`` learner's linear-Gaussian policy over DMP parameters, started
from the analytical player's demonstrations (:mod:`.demonstrations`); the hand-crafted side is
the ``analytical`` controller, which takes over the env's turn (:meth:`.env.TetherballEnv.
use_analytical_player`) and strokes closed-loop from the camera's estimates.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from shared.tasks.base import Outcome, TaskSpec, register_once
from shared.tasks.tetherball.demonstrations import record_demonstrations
from shared.tasks.tetherball.env import ENV_ID, TetherballEnv
from shared.tasks.tetherball.players import AnalyticalSettings

# No time limit: the env terminates every turn after its one step itself. A TimeLimit of 1 would
# also truncate that step, so every turn came back both terminated and truncated (check_env on
# the registered id failed: "truncates after 1 step").
MAX_EPISODE_STEPS = None


def register_env() -> None:
    register_once(ENV_ID, "shared.tasks.tetherball.env:TetherballEnv", MAX_EPISODE_STEPS)


register_env()


def make_tetherball(**kwargs: Any) -> gym.Env:
    return gym.make(ENV_ID, **kwargs)


class AnalyticalController:
    """The analytical player behind the Controller interface: it hands the env its settings
    once, then returns a placeholder action the env ignores."""

    def __init__(self, env: gym.Env | None, **settings: Any) -> None:
        self.settings = AnalyticalSettings(**settings)  # unknown settings: TypeError
        self._action: np.ndarray | None = None
        if env is None:  # only checking the settings (zenrl tune does, before playing)
            return
        unwrapped = env.unwrapped
        if not isinstance(unwrapped, TetherballEnv):
            raise TypeError(f"the analytical player plays zenrl/Tetherball-v0, not {unwrapped}")
        unwrapped.use_analytical_player(self.settings)
        self._action = np.zeros(env.action_space.shape or (), np.float32)

    def reset(self) -> None:
        pass

    def act(self, obs: Any, rng: np.random.Generator) -> np.ndarray:
        if self._action is None:
            raise RuntimeError("the analytical player acts through its env: build it with one")
        return self._action


def match_side(name: str, factory: Any, env: TetherballEnv, rng: np.random.Generator) -> Any:
    """A contender (a controller factory) as a player in a match on ``env``'s court: the
    analytical player, by name or as a tuned controller file, strokes itself; any other
    policy strokes with the DMP weights it picks from each turn's context."""
    from shared.tasks.tetherball.match import AnalyticalSide, LearnedSide

    controller = factory(env)
    inner = getattr(getattr(controller, "policy", None), "controller", controller)
    if isinstance(inner, AnalyticalController):
        return AnalyticalSide(name, inner.settings)

    def theta(context: np.ndarray) -> np.ndarray:
        return np.asarray(controller.act(np.asarray(context, np.float32), rng))

    return LearnedSide(name, theta, env.stroke, env.context_delay_s, env.observe)


def tetherball_matches(
    contenders: Mapping[str, Any],
    matches: int,
    seed: int,
    task_args: Mapping[str, Any],
    rules: Mapping[str, Any] | None = None,
) -> list[dict]:
    """Table I: ``matches`` full matches between two contenders (the ``analytical`` controller
    or learned policies), swapping court sides every match; ``rules``: fields of
    :class:`~.match.MatchRules` that differ from its defaults."""
    from shared.tasks.tetherball.match import match_table

    sides, results = _played_matches(contenders, matches, seed, task_args, rules)
    return match_table(sides, results)


def tetherball_match_outcomes(
    contenders: Mapping[str, Any],
    matches: int,
    seed: int,
    task_args: Mapping[str, Any],
    rules: Mapping[str, Any] | None = None,
) -> list[int]:
    """The same matches as :func:`tetherball_matches`, each for the first contender: +1 won,
    0 drawn, -1 lost (what paired statistics over matches need)."""
    from shared.tasks.tetherball.match import match_outcomes

    _, results = _played_matches(contenders, matches, seed, task_args, rules)
    return match_outcomes(results, 0)


def _played_matches(
    contenders: Mapping[str, Any],
    matches: int,
    seed: int,
    task_args: Mapping[str, Any],
    rules: Mapping[str, Any] | None,
) -> tuple[Any, list[Any]]:
    from shared.tasks.tetherball.match import MatchRules, play_match_results

    try:
        match_rules = MatchRules(**dict(rules or {}))
    except TypeError as exc:
        raise ValueError(f"unknown tetherball match rule in {dict(rules or {})}: {exc}") from None
    if len(contenders) != 2:
        raise ValueError(f"a tetherball match needs two players, got {len(contenders)}")
    env = TetherballEnv(**dict(task_args))
    rng = np.random.default_rng(seed)
    try:
        sides = tuple(match_side(name, f, env, rng) for name, f in contenders.items())
        return sides, play_match_results(env.court, sides, matches, seed, match_rules)
    finally:
        env.close()


def judge_tetherball(
    terminated: bool, truncated: bool, info: Mapping[str, Any], episode_return: float
) -> Outcome:
    outcome = str(info.get("outcome", "miss"))
    return Outcome(outcome, outcome == "hit")


TETHERBALL = TaskSpec(
    name="tetherball",
    make_env=make_tetherball,
    controllers={"analytical": AnalyticalController},
    judge=judge_tetherball,
    description="Robot tetherball: one turn of a series-elastic arm (zenrl/Tetherball-v0)",
    demonstrations=record_demonstrations,
    two_player_matches=tetherball_matches,
)

__all__ = ["ENV_ID", "TETHERBALL", "AnalyticalController", "TetherballEnv", "make_tetherball"]
