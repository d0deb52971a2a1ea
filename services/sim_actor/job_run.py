"""One actor on one job: its env, policy and writer, the on-policy quota, and the step loop.

:class:`JobRun` is made by :meth:`services.sim_actor.actor.SimActor.run_job` once the actor has
joined the job (its token held, the job's weights in hand, a learner subscribed); ``loop`` acts
until the job ends or the pool moves the actor on. :class:`JobResume` is what the actor keeps of
a job it left, so that a rejoin continues its streams.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
import zlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from services.common.jobs import DropCounter, JobEvents, fetch_active_jobs
from services.common.weights import WeightsFollower
from services.sim_actor.pool import (
    JobPeers,
    actor_members,
    should_leave_for_cap,
    should_make_room,
    spare_actors,
)
from shared.bus.interface import Publisher
from shared.bus.messages import EpisodeSummary, ServiceStats, encode_message
from shared.experience import TransitionWriter
from shared.experiment import Experiment
from shared.policies.loading import Policy, acting_policy
from shared.seeds import training_env_seed
from shared.tasks import get_task

if TYPE_CHECKING:  # only for annotations: actor.py imports this module
    from services.sim_actor.actor import SimActor

log = logging.getLogger(__name__)

EPISODE_LOG_LENGTH = 50_000  # summaries kept per job (about 10 MB at most)


@dataclass
class JobResume:
    """Where an actor stopped on a job it left, so that a rejoin continues its streams."""

    seq: int = 0
    episode_seq: int = 0
    episode_id: int = 0
    joins: int = 0
    drops: DropCounter = field(default_factory=DropCounter)  # this job's, over every join
    stats_seq: int = 0
    # The episode summaries sent on the job, newest kept: the API asks for them after its own
    # restart (``keys.episode_log``), so a curve loses nothing sent while it was down.
    episode_log: collections.deque[bytes] = field(
        default_factory=lambda: collections.deque(maxlen=EPISODE_LOG_LENGTH)
    )


class JobRun:
    """State of one actor on one job: env, policy, writer and the on-policy quota."""

    def __init__(
        self,
        actor: SimActor,
        experiment: Experiment,
        job_id: str,
        events: JobEvents,
        follower: WeightsFollower,
        peers: JobPeers,
        transitions: Publisher,
        episodes: Publisher,
        stats: Publisher,
        resume: JobResume,
    ) -> None:
        self.actor, self.job_id, self.events, self.follower = actor, job_id, events, follower
        self.peers = peers
        self.transitions, self.episodes, self.stats = transitions, episodes, stats
        self.next_stats = 0.0  # the first report goes out at the first step
        self.limits = experiment.actors
        self.task = get_task(experiment.task)
        # A vectorised actor steps K envs side by side; env 0 is the one a plain actor has.
        self.envs = [
            self.task.make_env(**experiment.task_args)
            for _ in range(experiment.actors.envs_per_actor)
        ]
        self.env = self.envs[0]
        self.budget_steps = experiment.budget.env_steps
        entropy = [experiment.seed, zlib.crc32(actor.run_id.encode())]
        if resume.joins:  # a rejoin plays new episodes, not the first join's again
            entropy.append(resume.joins)
        resume.joins += 1
        seed_seq = np.random.SeedSequence(entropy)
        self.rng = np.random.default_rng(seed_seq)
        self.env_seeds = [training_env_seed(seed_seq)] + [
            training_env_seed(np.random.SeedSequence([*entropy, 0x5EC, k]))
            for k in range(1, len(self.envs))
        ]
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
        self.resume = resume
        self.seq = resume.seq
        self.episode_seq = resume.episode_seq
        self.next_pool_check = time.monotonic() + actor.options.pool_check_s
        # From here on a version the actor cannot act with is dropped (`unusable`) and the one
        # held stays: a well-formed but hostile weights message must not empty the job.
        space = self.env.observation_space
        follower.set_check(lambda weights: acting_policy(weights, space))
        if follower.current is None:
            follower.require(actor.options.weights_timeout_s)
        self._install_weights()

    def _install_weights(self) -> None:
        weights = self.follower.current
        assert weights is not None
        self.policy: Policy = self.follower.built
        self.version = weights.version
        # Curricula that depend on training progress (e.g. the emitter task's threshold
        # schedule) read the learner's global step count, not this actor's own.
        for env in self.envs:
            set_progress = getattr(env.unwrapped, "set_training_progress", None)
            if set_progress is not None:
                set_progress(int(weights.meta.get("env_steps", 0)), self.budget_steps)
        self.rows_at_version = self.episodes_at_version = 0
        self.quota_amount: int | None = None  # rows or episodes per version, over all actors
        self.quota_in_episodes = False
        for key, in_episodes in (("rows_per_version", False), ("episodes_per_version", True)):
            amount = weights.meta.get(key)
            if isinstance(amount, int) and amount > 0:
                self.quota_amount, self.quota_in_episodes = amount, in_episodes

    def _quota_reached(self) -> bool:
        """Has this actor played its share of the version? The share is taken over the actors
        serving now, not when the version came: the first version comes while peers are still
        joining, and a share set then (all of it, for an actor that saw only itself) would
        over-play that version and shift every later batch off its version's episodes."""
        if self.quota_amount is None:
            return False
        done = self.episodes_at_version if self.quota_in_episodes else self.rows_at_version
        return done >= math.ceil(self.quota_amount / max(1, self.peers.count()))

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
        started = time.perf_counter()
        try:
            deadline = time.monotonic() + self.actor.options.sync_wait_s
            while (remaining := deadline - time.monotonic()) > 0:
                if self.follower.wait_newer(min(0.2, remaining)):
                    return True
                self.events.poll()
                if self.events.finished:
                    return False
            return False
        finally:
            self.actor.timing.add("wait", time.perf_counter() - started)

    def _time_to_move(self) -> bool:
        """Every ``pool_check_s``: should this actor leave its job for the pool? One liveliness
        query; the active jobs are asked for only when this job has actors to spare."""
        now = time.monotonic()
        if now < self.next_pool_check:
            return False
        self.next_pool_check = now + self.actor.options.pool_check_s
        actor_id = self.actor.options.actor_id
        members = actor_members(self.actor.bus)
        if should_leave_for_cap(actor_id, self.job_id, self.limits, members):
            log.info(
                "actor %s: job %s is over its %d actors, leaving",
                actor_id,
                self.job_id,
                self.limits.count,
            )
            return True
        if spare_actors(self.job_id, self.limits, members) == 0:
            return False
        others = [
            s
            for s in self.actor.joinable(fetch_active_jobs(self.actor.bus))
            if s.job_id != self.job_id
        ]
        if should_make_room(actor_id, self.job_id, self.limits, members, others):
            log.info("actor %s leaves job %s for a job below its minimum", actor_id, self.job_id)
            return True
        return False

    def _choose(self, obs: list[np.ndarray]) -> list[tuple[object, float]]:
        """Each env's ``(action, logp)``: one batched call where the policy has one (an MLP),
        else one call per env; one env is a plain actor's single call."""
        batched = getattr(self.policy, "select_actions", None)
        if len(obs) == 1 or batched is None:
            return [self.policy.select_action(np.asarray(o, np.float32), self.rng) for o in obs]
        actions, logps = batched(np.asarray(obs, np.float32), self.rng)
        if actions.ndim == 1:
            return [(int(a), float(lp)) for a, lp in zip(actions, logps, strict=True)]
        return [(a, float(lp)) for a, lp in zip(actions, logps, strict=True)]

    def loop(self, stop: threading.Event) -> bool:
        """Act until the job ends or ``stop`` (False), or until the pool moves this actor to
        another job (True). Each pass chooses every env's action and steps each env once."""
        envs = self.envs
        k = len(envs)
        obs = [env.reset(seed=seed)[0] for env, seed in zip(envs, self.env_seeds, strict=True)]
        # An episode's id is taken at its first step, so a cut one is never reused and an env
        # reset but never stepped uses none.
        next_episode_id = self.resume.episode_id
        episode_ids = [-1] * k
        step_index, episode_return = [0] * k, [0.0] * k
        # A plain actor ships at every episode's end (whole episodes reach the learner at once);
        # a vectorised one ships full batches.
        ship_at_episode_end = k == 1
        left = False
        clock, timing = time.perf_counter, self.actor.timing
        while not stop.is_set():
            started, waited = clock(), timing.seconds["wait"]
            self.events.poll()
            if self.events.finished:
                break
            if self._time_to_move():
                left = True
                break
            self._refresh_weights()
            clip = getattr(self.policy, "clip_action", None)
            if time.monotonic() >= self.next_stats:
                self._report_stats()
            polled = clock()
            # The bus's share of this stretch is what the wait for the next version did not take.
            timing.add("bus", polled - started - (timing.seconds["wait"] - waited))
            chosen = self._choose(obs)
            acted = clock()
            timing.add("policy", acted - polled)
            for j, env in enumerate(envs):
                action, logp = chosen[j]
                env_action = clip(action) if clip is not None else action
                before_step = clock()
                next_obs, reward, terminated, truncated, info = env.step(env_action)
                stepped = clock()
                timing.add("env", stepped - before_step)
                if step_index[j] == 0:
                    episode_ids[j], next_episode_id = next_episode_id, next_episode_id + 1
                reward = float(reward)
                self.writer.add(
                    obs[j],
                    action,
                    reward,
                    next_obs,
                    terminated,
                    truncated,
                    episode_ids[j],
                    step_index[j],
                    self.version,
                    logp=logp,
                )
                self.rows_at_version += 1
                self.actor.env_steps += 1
                episode_return[j] += reward
                step_index[j] += 1
                recorded = clock()
                timing.add("record", recorded - stepped)
                if self.writer.full:
                    self._ship()
                if terminated or truncated:
                    if ship_at_episode_end:
                        self._ship()
                    self._report_episode(
                        episode_ids[j], episode_return[j], step_index[j], terminated, truncated,
                        info,
                    )  # fmt: skip
                    self.episodes_at_version += 1
                    step_index[j], episode_return[j] = 0, 0.0
                    shipped = clock()
                    timing.add("bus", shipped - recorded)
                    obs[j], _ = env.reset()
                    timing.add("env", clock() - shipped)
                else:
                    timing.add("bus", clock() - recorded)
                    obs[j] = next_obs
        self._ship()
        self._report_stats()
        for env in envs:
            env.close()
        self.resume.seq, self.resume.episode_seq = self.seq, self.episode_seq
        self.resume.episode_id = next_episode_id
        return left

    def _report_stats(self) -> None:
        self.next_stats = time.monotonic() + self.actor.options.stats_period_s
        report = ServiceStats(
            job_id=self.job_id,
            role="actor",
            instance_id=self.actor.options.actor_id,
            seq=self.resume.stats_seq,
            dropped=self.resume.drops.by_channel(),
            episodes_sent=self.episode_seq,
        )
        self.stats.put(encode_message(report))
        self.resume.stats_seq += 1

    def _report_episode(
        self,
        episode_id: int,
        episode_return: float,
        length: int,
        terminated: bool,
        truncated: bool,
        info: dict,
    ) -> None:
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
        payload = encode_message(summary)
        self.episodes.put(payload)
        self.actor.log_episode(self.resume, payload)
        self.episode_seq += 1
        self.actor.episodes += 1
