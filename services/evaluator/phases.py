"""The thesis's protocol (Vikram, Section 5.2): train in phases, evaluate greedily after each.

One *experiment* is ``phases`` rounds of ``train_episodes`` exploring episodes followed by
``eval_episodes`` greedy ones, from the same start. The learner is the same object the learner
service hosts (built by the registry from the experiment's algorithm section), it learns from the
same transition batches, and the actor side acts through the same published-weights policy
(:func:`shared.policies.loading.policy_from_weights`); only the bus is left out, because the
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

from shared.algorithms.registry import ALGORITHMS, TaskContext, validate_algorithm
from shared.evaluation import run_episode
from shared.lessons import play_episode
from shared.policies.loading import LearnedController, policy_from_weights
from shared.tasks.base import TaskSpec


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


def train_episode(task: TaskSpec, env: Any, learner: Any, seed: int, episode_id: int) -> str:
    """One exploring episode with the learner's published policy, fed back to it; the outcome."""
    params, meta = learner.get_variables()
    policy = policy_from_weights(params, meta)

    def act(obs: Any, rng: np.random.Generator) -> Any:
        return policy.select_action(np.asarray(obs, np.float32), rng)[0]

    episode = play_episode(task, env, act, seed)
    learner.observe(episode.as_batch("protocol", episode_id))
    while learner.ready():
        learner.update()
    return episode.outcome


def build_learner(
    task: TaskSpec, task_args: Mapping[str, Any], algorithm: str, config: Mapping[str, Any],
    seed: int, obs_space: Any, action_space: Any,
) -> Any:  # fmt: skip
    """The learner the service would host for this algorithm section and seed."""
    cfg = validate_algorithm(algorithm, dict(config), seed)
    context = TaskContext(task, dict(task_args), seed)
    return ALGORITHMS[algorithm]().build(cfg, obs_space, action_space, context)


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
        learner = build_learner(task, task_args, algorithm, config, seed, env.observation_space,
                                env.action_space)  # fmt: skip
        seeds = np.random.SeedSequence([seed, 0x5EED]).generate_state(
            phases * (train_episodes + eval_episodes)
        )
        results, trained, k = [], 0, 0
        for phase in range(1, phases + 1):
            train_outcomes = []
            for _ in range(train_episodes):
                train_outcomes.append(train_episode(task, env, learner, int(seeds[k]), trained))
                trained, k = trained + 1, k + 1
            greedy = LearnedController(policy_from_weights(*learner.get_variables()))
            played = []
            for _ in range(eval_episodes):
                played.append(run_episode(task, env, greedy, int(seeds[k])))
                k += 1
            results.append(
                PhaseResult(
                    phase=phase,
                    train_episodes_so_far=trained,
                    outcomes=tuple(r.outcome for r in played),
                    lengths=tuple(r.length for r in played),
                    train_goal_rate=float(np.mean([o == "goal" for o in train_outcomes])),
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
