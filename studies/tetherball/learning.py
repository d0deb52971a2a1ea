"""A REPS learning run in process, and the greedy hit rates it is measured by."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from shared.algorithms.loop import TrainingLoop
from shared.policies.loading import LearnedController
from shared.tasks import get_task
from studies.common.learners import build_learner
from studies.tetherball.defaults import EVAL_SEEDS, LEARN_SEEDS, OWN_MATCH_SEED, TASK


def _greedy_stroke(env: Any, policy: Any) -> Callable[[np.ndarray], np.ndarray]:
    """obs -> theta: a policy's mean stroke, clipped; with ``policy=None`` the analytical
    player already set on ``env`` strokes, and theta is ignored (at rest)."""
    if policy is None:
        rest = np.zeros(env.action_space.shape, np.float32)
        return lambda obs: rest
    controller = LearnedController(policy)
    return lambda obs: controller.act(obs, np.random.default_rng(0))


def greedy_hit_rate(env: Any, policy: Any, seeds: Sequence[int]) -> float:
    """Hit rate of a policy's mean stroke (or, with ``policy=None``, of the analytical
    player already set on ``env``) on the throws of ``seeds``."""
    stroke = _greedy_stroke(env, policy)
    hits = 0
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        hits += env.step(stroke(obs))[4]["outcome"] == "hit"
    return hits / max(1, len(seeds))


def own_match_hit_rate(env: Any, policy: Any, turns: int) -> tuple[float, float]:
    """Hit rate of a policy's mean stroke (or, with ``policy=None``, of the analytical player
    already set on ``env``) over ``turns`` turns of its own matches against the analytical
    player, and the analytical player's hit rate in its returns of them: ``env`` has
    ``opening="rally"``, and its matches start from :data:`OWN_MATCH_SEED`. Unlike fixed
    throws, these turns follow the player's own strokes, as in Table I."""
    stroke = _greedy_stroke(env, policy)
    obs, _ = env.reset(seed=OWN_MATCH_SEED)
    hits = returns = returned = 0
    for _ in range(turns):
        info = env.step(stroke(obs))[4]
        hits += info["outcome"] == "hit"
        if "opponent_outcome" in info:  # absent where the turn ended the match
            returns += 1
            returned += info["opponent_outcome"] == "hit"
        obs, _ = env.reset()
    return hits / max(1, turns), returned / returns if returns else math.nan


class _Evaluation:
    """The greedy measures of one iteration's starting policy (NaN where not measured)."""

    def __init__(
        self, env: Any, own_env: Any, eval_every: int, eval_episodes: int, own_turns: int
    ) -> None:
        self.env, self.own_env, self.every, self.own_turns = env, own_env, eval_every, own_turns
        self.seeds = [EVAL_SEEDS + i for i in range(eval_episodes)]
        self.evaluated: list[tuple[int, dict[str, np.ndarray], dict]] = []

    def __call__(self, iteration: int, loop: TrainingLoop) -> tuple[float, float, float]:
        greedy = own = opponent = float("nan")
        if self.every and iteration % self.every == 0:
            self.evaluated.append((iteration, *loop.learner.variables()))
            greedy = greedy_hit_rate(self.env, loop.policy, self.seeds)
            if self.own_env is not None:
                own, opponent = own_match_hit_rate(self.own_env, loop.policy, self.own_turns)
        return greedy, own, opponent


def _row(iteration: int, played: int, returns: list, hits: list, measured: tuple) -> dict:
    greedy, own, opponent = measured
    return {
        "iteration": float(iteration),
        "episodes": float(played),
        "mean_return": float(np.mean(returns)),
        "hit_rate": float(np.mean(hits)),
        "greedy_hit_rate": greedy,
        "own_match_hit_rate": own,
        "opponent_own_match_hit_rate": opponent,
    }


def reps_run(
    config: Mapping[str, Any],
    task_args: Mapping[str, Any],
    seed: int,
    episodes: int,
    eval_every: int = 0,
    eval_episodes: int = 20,
    eval_task_args: Mapping[str, Any] | None = None,
    own_match_turns: int = 0,
) -> dict[str, Any]:
    """One REPS learning run in process: per iteration, the exploring rollouts' mean return
    and hit rate, and (every ``eval_every`` iterations) the greedy hit rate on fixed throws,
    played on an env of ``eval_task_args`` where they differ from ``task_args`` (a rally's
    turns depend on the turns before them, so they cannot be fixed); with
    ``own_match_turns``, also the greedy hit rate in that many turns of its own matches
    (:func:`own_match_hit_rate`, on ``eval_task_args`` with ``opening="rally"``). Besides
    the final policy it returns each evaluated one (``evaluated``: iteration, params, meta).

    An iteration is the rollouts between two REPS updates: the loop plays one-step episodes
    until the learner is ready and updates it; each iteration's policy is measured before its
    first rollout."""
    from shared.tasks.tetherball.env import TetherballEnv

    env = TetherballEnv(**dict(task_args))
    eval_env, own_env = env, None
    try:
        if eval_task_args is not None and dict(eval_task_args) != dict(task_args):
            eval_env = TetherballEnv(**dict(eval_task_args))
        if own_match_turns:
            own_env = TetherballEnv(**{**dict(eval_task_args or task_args), "opening": "rally"})
        learner = build_learner(
            get_task(TASK), task_args, "reps", config, seed, env.observation_space, env.action_space
        )
        loop = TrainingLoop(env, learner, np.random.default_rng([seed, 0x7E7B]), 1, "figures")
        evaluation = _Evaluation(eval_env, own_env, eval_every, eval_episodes, own_match_turns)
        start_params = learner.variables()[0]
        rows: list[dict[str, float]] = []
        returns: list[float] = []
        hits: list[bool] = []
        measured = evaluation(0, loop)
        for played in range(1, episodes + 1):
            episode = loop.episode(seed=LEARN_SEEDS + 10_000 * seed + played - 1)
            returns.append(episode.episode_return)
            hits.append(episode.info["outcome"] == "hit")
            if len(loop.updates) > len(rows) or played == episodes:  # the iteration ends
                rows.append(_row(len(rows), played, returns, hits, measured))
                returns, hits = [], []
                if played < episodes:
                    measured = evaluation(len(rows), loop)
        params, meta = learner.variables()
        return {
            "rows": rows,
            "params": params,
            "start_params": start_params,
            "meta": meta,
            "evaluated": evaluation.evaluated,
        }
    finally:
        env.close()
        if eval_env is not env:
            eval_env.close()
        if own_env is not None:
            own_env.close()
