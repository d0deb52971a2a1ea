"""The thesis's protocol (Vikram, Section 5.2): train in phases, evaluate greedily after each.

One *experiment* is ``phases`` rounds of ``train_episodes`` exploring episodes followed by
``eval_episodes`` greedy ones, from the same start. The learner is the same object the learner
service hosts (built by the registry from the experiment's algorithm section); it trains through
:class:`shared.algorithms.loop.TrainingLoop`, which plays the published-weights policy as an actor
does and hands over each episode as one transition batch. Only the bus is left out, because the
protocol is sequential - each evaluation must see exactly the episodes trained before it.

Per phase the thesis reports the goal-reached percentage, the average steps before a collision
(over the evaluation episodes that collided) and the average steps to the goal (over those that
reached it); :func:`run_experiment` returns those numbers for every phase.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from shared.algorithms.loop import TrainingLoop
from shared.evaluation import run_episode
from shared.policies.loading import LearnedController, policy_from_weights
from shared.seeds import training_seeds
from shared.tasks.base import TaskSpec
from studies.common.learners import build_learner


@dataclasses.dataclass(frozen=True)
class PhaseResult:
    phase: int  # 1-based, as the thesis's "Evaluation No."
    train_episodes_so_far: int
    outcomes: tuple[str, ...]  # one label per evaluation episode
    lengths: tuple[int, ...]
    train_goal_rate: float  # goal-reached share of this phase's training episodes

    @property
    def goal_rate(self) -> float:
        return sum(o == "goal" for o in self.outcomes) / len(self.outcomes)

    def mean_steps(self, outcome: str) -> float | None:
        steps = [n for o, n in zip(self.outcomes, self.lengths, strict=True) if o == outcome]
        return float(np.mean(steps)) if steps else None


def train_episode(task: TaskSpec, loop: TrainingLoop, seed: int) -> str:
    """One exploring episode from ``seed``, fed back to the learner whole; its outcome. Its
    actions are drawn from a generator of the same seed, so that each episode of the protocol
    replays on its own."""
    played = loop.episode(seed, np.random.default_rng(seed))
    return task.outcome(
        played.terminated, played.truncated, played.info, played.episode_return
    ).label


def run_experiment(
    task: TaskSpec,
    algorithm: str,
    config: Mapping[str, Any],
    seed: int,
    task_args: Mapping[str, Any] | None = None,
    phases: int = 20,
    train_episodes: int = 10,
    eval_episodes: int = 5,
) -> list[PhaseResult]:
    """One experiment of the protocol; every episode's seed derives from ``seed``."""
    task_args = dict(task_args or {})
    env = task.make_env(**task_args)
    try:
        learner = build_learner(
            task, task_args, algorithm, config, seed, env.observation_space, env.action_space
        )
        loop = TrainingLoop(env, learner, np.random.default_rng(seed), None, run_id="protocol")
        seeds = iter(
            training_seeds(
                np.random.SeedSequence([seed, 0x5EED]), phases * (train_episodes + eval_episodes)
            )
        )
        results = []
        for phase in range(1, phases + 1):
            trained = [train_episode(task, loop, next(seeds)) for _ in range(train_episodes)]
            greedy = LearnedController(policy_from_weights(*learner.variables()))
            played = [run_episode(task, env, greedy, next(seeds)) for _ in range(eval_episodes)]
            results.append(
                PhaseResult(
                    phase=phase,
                    train_episodes_so_far=loop.episodes,
                    outcomes=tuple(r.outcome for r in played),
                    lengths=tuple(r.length for r in played),
                    train_goal_rate=float(np.mean([o == "goal" for o in trained])),
                )
            )
        return results
    finally:
        env.close()


def phase_table(experiments: Sequence[Sequence[PhaseResult]]) -> list[dict[str, Any]]:
    """Tables 3-4: per phase, the means over experiments (steps only over episodes that had them).

    Steps are averaged over all evaluation episodes with that outcome, pooled across the
    experiments, and reported as None ("na" in the thesis) when no episode had it.
    """
    rows = []
    for i in range(len(experiments[0])):
        phase = [experiment[i] for experiment in experiments]
        pooled = [(o, n) for r in phase for o, n in zip(r.outcomes, r.lengths, strict=True)]

        def mean_of(label: str, pooled: list = pooled) -> float | None:
            steps = [n for o, n in pooled if o == label]
            return float(np.mean(steps)) if steps else None

        rates = [r.goal_rate for r in phase]
        rows.append(
            {
                "phase": phase[0].phase,
                "runs": sum(len(r.outcomes) for r in phase),
                "goal_pct": 100.0 * float(np.mean(rates)),
                "goal_pct_sd": 100.0 * float(np.std(rates, ddof=1)) if len(rates) > 1 else 0.0,
                "steps_before_collision": mean_of("bump"),
                "steps_to_goal": mean_of("goal"),
                "timeout_pct": 100.0 * sum(o == "timeout" for o, _ in pooled) / len(pooled),
                "train_goal_pct": 100.0 * float(np.mean([r.train_goal_rate for r in phase])),
            }
        )
    return rows


def first_phase_reaching(table: Sequence[Mapping[str, Any]], goal_pct: float) -> int | None:
    """The first phase whose mean goal percentage reaches ``goal_pct`` (None: never)."""
    for row in table:
        if row["goal_pct"] >= goal_pct:
            return int(row["phase"])
    return None
