"""The sim actor's loop: join a job, act with the current weights, stream batches and summaries.

Weights are taken at step boundaries, which are safe points for every learner here because each
row records the policy version (and the behaviour log-probability) that produced it. For
on-policy learners the weights carry ``meta["rows_per_version"]``: after its share of that many
rows the actor waits briefly for the next version, so that little data goes stale. Batch
learners that evaluate one policy per batch of episodes (LSPI) carry
``meta["episodes_per_version"]`` instead: the actor finishes its share of episodes with one
version and then waits, so each batch is played by the policy it evaluates.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
import zlib
from dataclasses import dataclass

import numpy as np

from services.common.jobs import DropCounter, JobEvents, serve_jobs
from services.common.weights import WeightsFollower
from shared.bus import keys, qos
from shared.bus.interface import Bus, BusTimeout, Publisher
from shared.bus.messages import EpisodeSummary, JobSpec, encode_message
from shared.experience import TransitionWriter
from shared.experiment import Experiment, parse_experiment
from shared.policies.loading import Policy, policy_from_weights
from shared.tasks import get_task

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ActorOptions:
    actor_id: str
    weights_timeout_s: float = 60.0  # give up on a job whose learner never publishes weights
    sync_wait_s: float = 5.0  # on-policy: longest wait for the next version after a quota
    subscriber_wait_s: float = 5.0  # wait for a learner to subscribe before streaming
    idle_poll_s: float = 1.0  # how often to ask for jobs while idle


class SimActor:
    def __init__(self, bus: Bus, options: ActorOptions) -> None:
        keys.check_id(options.actor_id, "actor id")
        self.bus = bus
        self.options = options
        self.run_id = uuid.uuid4().hex[:12]  # fresh per start: learners tell restarts apart
        self.drops = DropCounter()
        self.env_steps = 0
        self.episodes = 0

    def run(self, stop: threading.Event, max_jobs: int | None = None) -> None:
        """Serve jobs until ``stop`` is set (or ``max_jobs`` jobs are finished)."""
        serve_jobs(
            self.bus, "actor", self.options.actor_id, stop,
            lambda spec: self.run_job(spec, stop),
            max_jobs=max_jobs, idle_poll_s=self.options.idle_poll_s,
        )  # fmt: skip

    def run_job(self, spec: JobSpec, stop: threading.Event) -> None:
        experiment = parse_experiment(spec.experiment)
        job_id = spec.job_id
        events = JobEvents(self.bus, job_id, self.drops)
        follower = WeightsFollower(self.bus, job_id, self.drops)
        member = self.bus.declare_alive(job_member_key(job_id, self.options.actor_id))
        transitions = self.bus.publisher(
            keys.transitions(job_id, self.options.actor_id), qos.EXPERIENCE
        )
        episodes = self.bus.publisher(keys.episodes(job_id, self.options.actor_id), qos.REPORTS)
        try:
            log.info("actor %s joins job %s", self.options.actor_id, job_id)
            follower.require(self.options.weights_timeout_s)
            if not transitions.wait_for_subscribers(self.options.subscriber_wait_s):
                raise BusTimeout(f"no learner subscribed to job {job_id}")
            _JobRun(self, experiment, job_id, events, follower, transitions, episodes).loop(stop)
        finally:
            for handle in (transitions, episodes, member, follower, events):
                handle.close()


def job_member_key(job_id: str, actor_id: str) -> str:
    return keys.job_member(job_id, "actor", actor_id)


class _JobRun:
    """State of one actor on one job: env, policy, writer and the on-policy quota."""

    def __init__(
        self,
        actor: SimActor,
        experiment: Experiment,
        job_id: str,
        events: JobEvents,
        follower: WeightsFollower,
        transitions: Publisher,
        episodes: Publisher,
    ) -> None:
        self.actor, self.job_id, self.events, self.follower = actor, job_id, events, follower
        self.transitions, self.episodes = transitions, episodes
        self.task = get_task(experiment.task)
        self.env = self.task.make_env(**experiment.task_args)
        self.budget_steps = experiment.budget.env_steps
        seed_seq = np.random.SeedSequence([experiment.seed, zlib.crc32(actor.run_id.encode())])
        self.rng = np.random.default_rng(seed_seq)
        self.env_seed = int(seed_seq.generate_state(1)[0])
        obs_shape = self.env.observation_space.shape or ()
        action_space = self.env.action_space
        discrete = action_space.dtype is not None and action_space.dtype.kind in "iu"
        self.writer = TransitionWriter(
            obs_shape=tuple(obs_shape),
            action_shape=() if discrete else tuple(action_space.shape or ()),
            action_dtype=np.int64 if discrete else np.float32,
            capacity=experiment.actors.batch_size,
            extras={"logp": ((), np.float32)},
        )
        self.seq = 0
        self.episode_seq = 0
        self._install_weights()

    def _install_weights(self) -> None:
        weights = self.follower.current
        assert weights is not None
        self.policy: Policy = policy_from_weights(weights.params, weights.meta)
        self.version = weights.version
        # Curricula that depend on training progress (e.g. the emitter task's threshold
        # schedule) read the learner's global step count, not this actor's own.
        set_progress = getattr(self.env.unwrapped, "set_training_progress", None)
        if set_progress is not None:
            set_progress(int(weights.meta.get("env_steps", 0)), self.budget_steps)
        self.rows_at_version = self.episodes_at_version = 0
        self.quota: int | None = None
        self.quota_in_episodes = False
        for key, in_episodes in (("rows_per_version", False), ("episodes_per_version", True)):
            amount = weights.meta.get(key)
            if isinstance(amount, int) and amount > 0:
                peers = self.actor.bus.alive(keys.job_member(self.job_id, "actor", "*"), 0.5)
                self.quota = math.ceil(amount / max(1, len(peers)))
                self.quota_in_episodes = in_episodes

    def _quota_reached(self) -> bool:
        if self.quota is None:
            return False
        done = self.episodes_at_version if self.quota_in_episodes else self.rows_at_version
        return done >= self.quota

    def _ship(self) -> None:
        if len(self.writer):
            batch = self.writer.flush(
                self.job_id, self.actor.options.actor_id, self.actor.run_id, self.seq
            )
            self.transitions.put(encode_message(batch))
            self.seq += 1

    def _refresh_weights(self) -> None:
        """At a safe point: take newer weights; at an on-policy quota, wait a little for them."""
        newer = self.follower.poll()
        if not newer and self._quota_reached():
            self._ship()
            newer = self._wait_for_next_version()
            if self.events.finished:
                return  # the job ended while waiting: the loop leaves at its next check
            if not newer:
                newer = self.follower.fetch(0.5)
            if not newer:  # no update came: the learner still wants this version
                self.rows_at_version = self.episodes_at_version = 0
        if newer:
            self._ship()  # a batch never mixes versions across a switch it cannot see
            self._install_weights()

    def _wait_for_next_version(self) -> bool:
        """Wait up to ``sync_wait_s`` for newer weights, in short slices so that the end of the
        job (no newer weights will ever come) is noticed at once, not after the whole wait."""
        deadline = time.monotonic() + self.actor.options.sync_wait_s
        while (remaining := deadline - time.monotonic()) > 0:
            if self.follower.wait_newer(min(0.2, remaining)):
                return True
            self.events.poll()
            if self.events.finished:
                return False
        return False

    def loop(self, stop: threading.Event) -> None:
        obs, _ = self.env.reset(seed=self.env_seed)
        episode_id, step_index, episode_return = 0, 0, 0.0
        while not stop.is_set():
            self.events.poll()
            if self.events.finished:
                break
            self._refresh_weights()
            action, logp = self.policy.select_action(np.asarray(obs, np.float32), self.rng)
            clip = getattr(self.policy, "clip_action", None)
            env_action = clip(action) if clip is not None else action
            next_obs, reward, terminated, truncated, info = self.env.step(env_action)
            reward = float(reward)
            self.writer.add(
                obs, action, reward, next_obs, terminated, truncated,
                episode_id, step_index, self.version, logp=logp,
            )  # fmt: skip
            self.rows_at_version += 1
            self.actor.env_steps += 1
            episode_return += reward
            step_index += 1
            if self.writer.full:
                self._ship()
            if terminated or truncated:
                self._ship()
                self._report_episode(
                    episode_id, episode_return, step_index, terminated, truncated, info
                )
                episode_id += 1
                self.episodes_at_version += 1
                step_index, episode_return = 0, 0.0
                obs, _ = self.env.reset()
            else:
                obs = next_obs
        self._ship()
        self.env.close()

    def _report_episode(
        self, episode_id: int, episode_return: float, length: int,
        terminated: bool, truncated: bool, info: dict,
    ) -> None:  # fmt: skip
        outcome = self.task.outcome(bool(terminated), bool(truncated), info, episode_return)
        summary = EpisodeSummary(
            job_id=self.job_id,
            actor_id=self.actor.options.actor_id,
            run_id=self.actor.run_id,
            seq=self.episode_seq,
            episode_id=episode_id,
            episode_return=episode_return,
            length=length,
            outcome=outcome.label,
            success=outcome.success,
            terminated=bool(terminated),
            policy_version=self.version,
            env_steps=self.actor.env_steps,
        )
        self.episodes.put(encode_message(summary))
        self.episode_seq += 1
        self.actor.episodes += 1
