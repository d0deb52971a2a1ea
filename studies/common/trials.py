"""Online learning trials (the modular-RL paper's protocol, Section 3.3): the learner acts and
learns at every decision, trial after trial, and each trial's outcome is its online result.

As in :mod:`studies.common.phases`, the learner is the object the learner service hosts and it
trains through :class:`shared.algorithms.loop.TrainingLoop`, here with one-row batches: it acts
through its published weights at the exploration temperature those carry and learns from each
decision before the next. Only the bus is left out, because learning here is decision by decision.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from shared.algorithms.loop import TrainingLoop
from shared.evaluation import run_episode
from shared.policies.loading import LearnedController, policy_from_weights
from shared.seeds import training_seeds
from shared.tasks.base import Controller, TaskSpec
from studies.common.learners import build_learner


@dataclasses.dataclass(frozen=True)
class Trial:
    trial: int  # 0-based
    outcome: str
    success: bool
    decisions: int
    states: tuple[int, ...]  # the discrete states visited, in order (for "configurations seen")
    info: dict[str, Any] = dataclasses.field(default_factory=dict)  # the last step's info
    episode_return: float = 0.0


class _Visits(gym.Wrapper):
    """Records the discrete state of every observation of the current episode, so that the
    training loop needs no per-step hook."""

    def __init__(self, task: TaskSpec, env: gym.Env) -> None:
        super().__init__(env)
        self.task = task
        self.states: list[int] = []

    def _state(self, obs: Any) -> int:
        if self.task.discrete_state is None:
            return -1
        index = self.task.discrete_state.index(np.asarray(obs, np.float32)[None])
        return int(np.asarray(index)[0])

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.states = [self._state(obs)]
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.states.append(self._state(obs))
        return obs, reward, terminated, truncated, info


def learning_trials(
    task: TaskSpec,
    algorithm: str,
    config: Mapping[str, Any],
    seed: int,
    trials: int,
    task_args: Mapping[str, Any] | None = None,
) -> tuple[list[Trial], Any]:
    """``trials`` online trials of a fresh learner; the trials and the learner after them."""
    task_args = dict(task_args or {})
    env = _Visits(task, task.make_env(**task_args))
    try:
        learner = build_learner(
            task, task_args, algorithm, config, seed, env.observation_space, env.action_space
        )
        loop = TrainingLoop(env, learner, np.random.default_rng(seed), 1, run_id="trials")
        seeds = training_seeds(np.random.SeedSequence([seed, 0x7E1A]), trials)
        results = []
        for trial in range(trials):
            # Each trial's actions come from a generator of its own seed, as in controller_trials.
            played = loop.episode(seeds[trial], np.random.default_rng(seeds[trial]))
            outcome = task.outcome(
                played.terminated, played.truncated, played.info, played.episode_return
            )
            results.append(
                Trial(
                    trial,
                    outcome.label,
                    outcome.success,
                    played.length,
                    tuple(env.states),
                    dict(played.info),
                    played.episode_return,
                )
            )
        return results, learner
    finally:
        env.close()


def controller_trials(
    task: TaskSpec,
    controller: Controller,
    seed: int,
    trials: int,
    task_args: Mapping[str, Any] | None = None,
) -> list[Trial]:
    """The same trials (same seeds) played by a fixed controller."""
    env = task.make_env(**dict(task_args or {}))
    try:
        seeds = training_seeds(np.random.SeedSequence([seed, 0x7E1A]), trials)
        out = []
        for trial in range(trials):
            result = run_episode(task, env, controller, seeds[trial])
            out.append(
                Trial(
                    trial,
                    result.outcome,
                    result.success,
                    result.length,
                    (),
                    episode_return=result.episode_return,
                )
            )
        return out
    finally:
        env.close()


def greedy_controller(learner: Any) -> LearnedController:
    """The learner's current policy, frozen and greedy."""
    return LearnedController(policy_from_weights(*learner.variables()))
