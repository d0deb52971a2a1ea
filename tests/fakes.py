"""Small fakes shared by the tests: a job source standing in for the API on a bus, hand-built
transition batches, a strict check_env, and a bounded wait."""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

from shared.algorithms.feed import LearnerFeed
from shared.bus import keys, qos
from shared.bus.interface import Bus
from shared.bus.messages import Control, JobSpec, TransitionBatch, encode_message

T = TypeVar("T")


class FakeJobSource:
    """Serves ``jobs/active`` like the API does and can publish control messages."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.jobs: list[JobSpec] = []
        self._handle = bus.serve(keys.jobs_active(), self._answer)

    def _answer(self, selector: str) -> list[tuple[str, bytes]]:
        return [(keys.jobs_active(), encode_message(spec)) for spec in self.jobs]

    def add(self, job_id: str, experiment: dict[str, Any]) -> JobSpec:
        spec = JobSpec(job_id=job_id, experiment=experiment)
        self.jobs.append(spec)
        return spec

    def stop(self, job_id: str) -> None:
        pub = self.bus.publisher(keys.control(job_id), qos.CONTROL)
        pub.put(encode_message(Control(job_id=job_id, command="stop", reason="test")))
        pub.close()

    def close(self) -> None:
        self._handle.close()


def tiny_cartpole_experiment(**overrides: Any) -> dict[str, Any]:
    experiment: dict[str, Any] = {
        "name": "tiny",
        "task": "cartpole",
        "seed": 3,
        "algorithm": {
            "name": "ppo",
            "config": {"n_steps": 256, "batch_size": 64, "n_epochs": 2},
        },
        "budget": {"env_steps": 1500},
        "actors": {"count": 2, "batch_size": 64},
        "evaluation": {
            "every_updates": 2,
            "episodes": 2,
            "final_episodes": 3,
            "baselines": ["pole_angle", "random"],
        },
        "checkpoint": {"every_updates": 2},
    }
    experiment.update(overrides)
    return experiment


@dataclasses.dataclass
class TransitionRows:
    """The fields of a TransitionBatch that the table learners read, for hand-built batches."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode_id: np.ndarray
    step_index: np.ndarray
    run_id: str = "run"
    extras: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def as_batch(self) -> TransitionBatch:
        """The rows as the TransitionBatch an actor would send (version 0), dtypes as given."""
        n = int(np.asarray(self.reward).shape[0])
        return TransitionBatch(
            job_id="job",
            actor_id="actor",
            run_id=self.run_id,
            seq=0,
            obs=np.asarray(self.obs),
            action=np.asarray(self.action),
            reward=np.asarray(self.reward),
            next_obs=np.asarray(self.next_obs),
            terminated=np.asarray(self.terminated),
            truncated=np.asarray(self.truncated),
            episode_id=np.asarray(self.episode_id),
            step_index=np.asarray(self.step_index),
            policy_version=np.zeros(n, np.int64),
            extras=dict(self.extras),
        )


class Fed:
    """The learner service's way into a learner (:class:`LearnerFeed`: one batch check bound to
    the spaces, whole episodes for a learner that takes them), for hand-built batches too."""

    def __init__(self, learner: Any, obs_space: gym.Space, action_space: gym.Space) -> None:
        self.feed = LearnerFeed(learner, obs_space, action_space)

    def __call__(self, batch: TransitionBatch | TransitionRows) -> int:
        """Rows the learner used; ``ValueError`` if the check or the learner refuses it."""
        return self.feed(batch.as_batch() if isinstance(batch, TransitionRows) else batch)


def check_env_without_warnings(
    env_id: str,
    allow: tuple[str, ...] = (),
    registered: bool = False,
    skip_render_check: bool = False,
    **kwargs: Any,
) -> None:
    """gymnasium's check_env on the unwrapped env (``registered``: on the env as ``gym.make``
    returns it, its registered wrappers and time limit included), failing on any warning it
    raises except those containing one of the ``allow`` phrases."""
    env = gym.make(env_id, **kwargs)
    if registered:  # the point here: gymnasium's advice to check the raw env is heard
        allow = (*allow, "is different from the unwrapped version")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env if registered else env.unwrapped, skip_render_check=skip_render_check)
    messages = [str(w.message) for w in caught]
    assert not [m for m in messages if not any(phrase in m for phrase in allow)], messages
    env.close()


def wait_for(predicate: Callable[[], T], timeout: float, what: str, period: float = 0.1) -> T:
    """``predicate()``'s first truthy value, polled every ``period``; fails past ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
