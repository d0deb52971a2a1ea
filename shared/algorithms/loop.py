"""The in-process training loop (Acme's environment loop): one actor and one learner, in turn.

It plays the learner's latest policy as an actor would - the same :class:`TransitionWriter`
columns, the same ``logp`` extra, a batch shipped when the writer is full or an episode ends -
and hands each batch to the learner, updating while the learner is ready. With no bus between
them every batch is played by the version it reaches, so nothing is ever stale. Studies, bench
and tests train through it; the learner service is the same loop split over the bus.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from shared.algorithms.base import Learner
from shared.algorithms.feed import LearnerFeed
from shared.bus.messages import TransitionBatch
from shared.experience import TransitionWriter
from shared.policies.loading import Policy, policy_from_weights


@dataclass(frozen=True)
class LoopEpisode:
    """One training episode as the loop played it."""

    index: int  # 0-based, over the run
    episode_return: float
    length: int
    terminated: bool
    truncated: bool
    info: dict[str, Any]
    policy_version: int  # the version that played its last step


@dataclass
class LoopUpdate:
    """One learner update: its metrics and the episodes played before it."""

    version: int  # the version the update produced
    episodes_played: int
    metrics: dict[str, float] = field(default_factory=dict)


def writer_for(env: gym.Env, capacity: int) -> TransitionWriter:
    """The actor's writer for this env: int64 actions for a discrete space, float32 otherwise."""
    space = env.action_space
    discrete = space.dtype is not None and space.dtype.kind in "iu"
    return TransitionWriter(
        obs_shape=tuple(env.observation_space.shape or ()),
        action_shape=() if discrete else tuple(space.shape or ()),
        action_dtype=np.int64 if discrete else np.float32,
        capacity=capacity,
        extras={"logp": ((), np.float32)},
    )


class TrainingLoop:
    """Plays ``env`` with ``learner``'s policy and trains it on what was played.

    ``batch_rows`` is the actor's batch size: a batch reaches the learner when that many rows are
    written or an episode ends; None sends each episode whole, as one batch (the env's time limit
    bounds its rows), for a protocol that hands the learner episode by episode. ``rng`` picks the
    actions, unless an episode is given its own.
    """

    def __init__(
        self,
        env: gym.Env,
        learner: Learner,
        rng: np.random.Generator,
        batch_rows: int | None,
        run_id: str = "loop",
    ) -> None:
        if batch_rows is None:
            batch_rows = getattr(env.spec, "max_episode_steps", None)
            if batch_rows is None:
                raise ValueError("batch_rows=None (whole episodes) needs an env with a time limit")
        if batch_rows < 1:
            raise ValueError(f"batch_rows must be at least 1, got {batch_rows}")
        self.env, self.learner, self.rng = env, learner, rng
        # The service's path into the learner: the batch check, episodes assembled if wanted.
        self.feed = LearnerFeed(learner, env.observation_space, env.action_space)
        self.writer = writer_for(env, batch_rows)
        self.run_id = run_id
        self.version = 0
        self.seq = 0
        self.episodes = 0
        self.updates: list[LoopUpdate] = []
        self.policy = self._policy()

    def _policy(self) -> Policy:
        params, meta = self.learner.variables()
        return policy_from_weights(params, meta)

    def _ship(self) -> None:
        if not len(self.writer):
            return
        batch: TransitionBatch = self.writer.flush("local", "local", self.run_id, self.seq)
        self.seq += 1
        self.feed(batch)
        while self.learner.ready():
            metrics = self.learner.update()
            self.version += 1
            self.updates.append(LoopUpdate(self.version, self.episodes, dict(metrics or {})))
            self.policy = self._policy()

    def episode(
        self, seed: int | None = None, rng: np.random.Generator | None = None
    ) -> LoopEpisode:
        """One training episode from ``env.reset(seed=seed)``, acting with ``rng`` if given
        (a protocol that seeds each episode's actions apart) or else the loop's."""
        rng = self.rng if rng is None else rng
        obs, _ = self.env.reset(seed=seed)
        total, step = 0.0, 0
        while True:
            action, logp = self.policy.select_action(np.asarray(obs, np.float32), rng)
            clip: Callable[[Any], Any] | None = getattr(self.policy, "clip_action", None)
            next_obs, reward, terminated, truncated, info = self.env.step(
                clip(action) if clip is not None else action
            )
            self.writer.add(
                obs,
                action,
                float(reward),
                next_obs,
                terminated,
                truncated,
                self.episodes,
                step,
                self.version,
                logp=logp,
            )
            total += float(reward)
            step += 1
            ended = bool(terminated or truncated)
            if self.writer.full or ended:
                version = self.version
                self._ship()
            if ended:
                played = LoopEpisode(
                    self.episodes,
                    total,
                    step,
                    bool(terminated),
                    bool(truncated),
                    dict(info),
                    version,
                )
                self.episodes += 1
                return played
            obs = next_obs

    def run(self, episodes: int, seeds: Iterator[int] | None = None) -> list[LoopEpisode]:
        """``episodes`` training episodes, each from the next of ``seeds`` (or unseeded)."""
        return [self.episode(None if seeds is None else next(seeds)) for _ in range(episodes)]
