"""Online learning trials (the modular-RL paper's protocol, Section 3.3): the learner acts and
learns at every decision, trial after trial, and each trial's outcome is its online result.

As in :mod:`services.evaluator.phases`, the learner is the object the learner service hosts, it
learns from the same one-row transition batches an actor would send, and it acts through its
published weights (:func:`shared.policies.loading.policy_from_weights`) at the exploration
temperature those carry; only the bus is left out, because learning here is decision by decision.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from services.evaluator.phases import build_learner
from shared.bus.messages import TransitionBatch
from shared.evaluation import run_episode
from shared.policies.loading import LearnedController, policy_from_weights
from shared.tasks.base import Controller, TaskSpec


@dataclasses.dataclass(frozen=True)
class Trial:
    trial: int  # 0-based
    outcome: str
    success: bool
    decisions: int
    states: tuple[int, ...]  # the discrete states visited, in order (for "configurations seen")
    info: dict[str, Any] = dataclasses.field(default_factory=dict)  # the last step's info
    episode_return: float = 0.0


def _row(obs: Any, action: int, reward: float, next_obs: Any, terminated: bool,
         truncated: bool, trial: int, step: int) -> TransitionBatch:  # fmt: skip
    def one(x: Any) -> np.ndarray:
        return np.asarray(x, np.float32)[None]

    return TransitionBatch(
        job_id="local", actor_id="local", run_id="trials", seq=step, obs=one(obs),
        action=np.array([action], np.int64), reward=np.array([reward], np.float32),
        next_obs=one(next_obs), terminated=np.array([terminated]),
        truncated=np.array([truncated]), episode_id=np.array([trial], np.int64),
        step_index=np.array([step], np.int64), policy_version=np.zeros(1, np.int64),
    )  # fmt: skip


def _state(task: TaskSpec, obs: Any) -> int:
    if task.discrete_state is None:
        return -1
    return int(np.asarray(task.discrete_state.index(np.asarray(obs, np.float32)[None]))[0])


def learning_trials(
    task: TaskSpec, algorithm: str, config: Mapping[str, Any], seed: int, trials: int,
    task_args: Mapping[str, Any] | None = None,
) -> tuple[list[Trial], Any]:  # fmt: skip
    """``trials`` online trials of a fresh learner; the trials and the learner after them."""
    task_args = dict(task_args or {})
    env = task.make_env(**task_args)
    try:
        learner = build_learner(task, task_args, algorithm, config, seed, env.observation_space,
                                env.action_space)  # fmt: skip
        seeds = np.random.SeedSequence([seed, 0x7E1A]).generate_state(trials)
        results = []
        for trial in range(trials):
            rng = np.random.default_rng(int(seeds[trial]))
            obs, _ = env.reset(seed=int(seeds[trial]))
            states, total, step = [_state(task, obs)], 0.0, 0
            while True:
                policy = policy_from_weights(*learner.get_variables())
                action = int(policy.select_action(np.asarray(obs, np.float32), rng)[0])
                next_obs, reward, terminated, truncated, info = env.step(action)
                learner.observe(_row(obs, action, float(reward), next_obs, bool(terminated),
                                     bool(truncated), trial, step))  # fmt: skip
                while learner.ready():
                    learner.update()
                total += float(reward)
                step += 1
                states.append(_state(task, next_obs))
                obs = next_obs
                if terminated or truncated:
                    break
            outcome = task.outcome(bool(terminated), bool(truncated), info, total)
            results.append(Trial(trial, outcome.label, outcome.success, step, tuple(states),
                                 dict(info), total))  # fmt: skip
        return results, learner
    finally:
        env.close()


def controller_trials(
    task: TaskSpec, controller: Controller, seed: int, trials: int,
    task_args: Mapping[str, Any] | None = None,
) -> list[Trial]:  # fmt: skip
    """The same trials (same seeds) played by a fixed controller."""
    env = task.make_env(**dict(task_args or {}))
    try:
        seeds = np.random.SeedSequence([seed, 0x7E1A]).generate_state(trials)
        out = []
        for trial in range(trials):
            result = run_episode(task, env, controller, int(seeds[trial]))
            out.append(Trial(trial, result.outcome, result.success, result.length, (),
                             episode_return=result.episode_return))  # fmt: skip
        return out
    finally:
        env.close()


def greedy_controller(learner: Any) -> LearnedController:
    """The learner's current policy, frozen and greedy."""
    return LearnedController(policy_from_weights(*learner.get_variables()))
