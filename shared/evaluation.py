"""Seeded evaluation episodes and their statistics: the maths behind the evaluator's tables.

Episode ``i`` of an evaluation uses env seed ``seed + i`` and an action RNG seeded from the same
number, so two policies evaluated with one seed face the same starting states.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from shared.bus.messages import EvaluationRow, MatchRow
from shared.tasks.base import Controller, TaskSpec

# Two-sided 95% Student-t quantiles for 1..30 degrees of freedom; 1.96 beyond.
_T95 = (
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
    2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
    2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
)  # fmt: skip


def ci95_half_width(values: Sequence[float]) -> float:
    """Half-width of the 95% confidence interval of the mean (Student t; 0 for one value)."""
    n = len(values)
    if n < 2:
        return 0.0
    std = float(np.std(np.asarray(values, dtype=np.float64), ddof=1))
    quantile = _T95[n - 2] if n - 1 <= len(_T95) else 1.96
    return quantile * std / math.sqrt(n)


@dataclass(frozen=True)
class EpisodeResult:
    episode_return: float
    length: int
    outcome: str
    success: bool


def run_episode(
    task: TaskSpec, env: gym.Env, controller: Controller, seed: int, max_steps: int = 1_000_000
) -> EpisodeResult:
    """Play one episode from ``env.reset(seed=seed)``; the controller's RNG comes from ``seed``."""
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    controller.reset()
    total, steps = 0.0, 0
    terminated = truncated = False
    while not (terminated or truncated) and steps < max_steps:
        obs, reward, terminated, truncated, info = env.step(controller.act(obs, rng))
        total += float(reward)
        steps += 1
    outcome = task.outcome(bool(terminated), bool(truncated), info, total)
    return EpisodeResult(total, steps, outcome.label, outcome.success)


def summarize(policy: str, results: Sequence[EpisodeResult]) -> EvaluationRow:
    returns = [r.episode_return for r in results]
    return EvaluationRow(
        policy=policy,
        episodes=len(results),
        mean_return=float(np.mean(returns)) if returns else 0.0,
        ci95_return=ci95_half_width(returns),
        mean_length=float(np.mean([r.length for r in results])) if results else 0.0,
        success_rate=float(np.mean([r.success for r in results])) if results else 0.0,
        outcomes=dict(sorted(Counter(r.outcome for r in results).items())),
    )


def evaluate(
    task: TaskSpec,
    policy: str,
    make_controller: Callable[[gym.Env], Controller],
    episodes: int,
    seed: int,
    task_args: dict[str, Any] | None = None,
) -> EvaluationRow:
    """Evaluate one policy over ``episodes`` seeded episodes on a fresh env."""
    return summarize(policy, play_episodes(task, make_controller, episodes, seed, task_args))


def play_episodes(
    task: TaskSpec,
    make_controller: Callable[[gym.Env], Controller],
    episodes: int,
    seed: int,
    task_args: dict[str, Any] | None = None,
) -> list[EpisodeResult]:
    """Every episode's result, episode ``i`` on seed ``seed + i``, on a fresh env: what paired
    comparisons need (two policies on the same seeds face the same episodes)."""
    env = task.make_env(**(task_args or {}))
    try:
        controller = make_controller(env)
        return [run_episode(task, env, controller, seed + i) for i in range(episodes)]
    finally:
        env.close()


def match(
    task: TaskSpec,
    contenders: dict[str, Callable[[gym.Env], Controller]],
    episodes: int,
    seed: int,
    task_args: dict[str, Any] | None = None,
) -> list[EvaluationRow]:
    """Every contender plays the same seeded episodes; one row each, in the order given."""
    return [
        evaluate(task, name, factory, episodes, seed, task_args)
        for name, factory in contenders.items()
    ]


def matches_against(
    task: TaskSpec,
    player: tuple[str, Callable[[gym.Env], Controller]],
    opponents: dict[str, Callable[[gym.Env], Controller]],
    matches: int,
    seed: int,
    task_args: dict[str, Any] | None = None,
) -> list[MatchRow]:
    """A two-player task's full matches of ``player`` against each opponent in turn, on the
    same seeds: two rows per opponent (its side first, as Table I lists the hand-crafted
    player first, then the player's). ``ValueError`` for a task without two-player matches."""
    if task.two_player_matches is None:
        raise ValueError(f"task {task.name!r} has no two-player matches")
    name, factory = player
    rows: list[MatchRow] = []
    for opponent, opponent_factory in opponents.items():
        table = task.two_player_matches(
            {opponent: opponent_factory, name: factory}, matches, seed, dict(task_args or {})
        )
        for side, other in ((table[0], table[1]), (table[1], table[0])):
            rows.append(
                MatchRow(
                    policy=str(side["policy"]),
                    opponent=str(other["policy"]),
                    matches=int(side["matches"]),
                    matches_won=int(side["matches_won"]),
                    score=int(side["score"]),
                    hit_rate=float(side["hit_rate"]),
                    turns=int(side["turns"]),
                )
            )
    return rows
