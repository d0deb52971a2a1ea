"""The sim actor's loop: join a job, act with the current weights, stream batches and summaries.

Weights are taken at step boundaries, which are safe points for every learner here because each
row records the policy version (and the behaviour log-probability) that produced it. For
on-policy learners the weights carry ``meta["rows_per_version"]``: after its share of that many
rows the actor waits briefly for the next version, so that little data goes stale. Batch
learners that evaluate one policy per batch of episodes (LSPI) carry
``meta["episodes_per_version"]`` instead: the actor finishes its share of episodes with one
version and then waits, so each batch is played by the policy it evaluates.

Actors are a pool shared by every active job (``pool.py``): an idle actor joins the job that
most needs actors, and every ``pool_check_s`` an actor whose job has actors to spare checks
whether another job is below its minimum; if so it leaves at a safe point (its pending batch
shipped, its membership token released) and joins that job. A job it left it may rejoin later:
its sequence numbers and episode ids on that job go on from where they stopped.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import random
import threading
import time
import uuid
import zlib
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import numpy as np

from services.common.jobs import DropCounter, JobEvents, fetch_active_jobs, serve_jobs
from services.common.weights import WeightsFollower
from services.sim_actor.pool import (
    JobPeers,
    JobStates,
    actor_members,
    neediest_job,
    should_leave_for_cap,
    should_make_room,
    spare_actors,
)
from services.sim_actor.timing import TimeShares
from shared.bus import keys, qos
from shared.bus.interface import Bus, BusTimeout, Publisher
from shared.bus.messages import EpisodeSummary, JobSpec, ServiceStats, encode_message
from shared.experience import TransitionWriter
from shared.experiment import Experiment, parse_experiment
from shared.policies.loading import Policy, acting_policy
from shared.tasks import get_task

log = logging.getLogger(__name__)


EPISODE_LOG_LENGTH = 50_000  # summaries kept per job (about 10 MB at most)


@dataclass(frozen=True)
class ActorOptions:
    actor_id: str
    weights_timeout_s: float = 60.0  # give up on a job whose learner never publishes weights
    sync_wait_s: float = 5.0  # on-policy: longest wait for the next version after a quota
    subscriber_wait_s: float = 5.0  # wait for a learner to subscribe before streaming
    idle_poll_s: float = 1.0  # how often to ask for jobs while idle
    pool_check_s: float = 3.0  # how often an actor with spare peers looks for a needier job
    stats_period_s: float = 2.0  # how often it reports its counts on the job (``stats``)


class _Closes(Protocol):
    def close(self) -> None: ...


_Handle = TypeVar("_Handle", bound=_Closes)


@dataclass
class _Resume:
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


class SimActor:
    def __init__(self, bus: Bus, options: ActorOptions) -> None:
        keys.check_id(options.actor_id, "actor id")
        self.bus = bus
        self.options = options
        self.run_id = uuid.uuid4().hex[:12]  # fresh per start: learners tell restarts apart
        self.env_steps = 0
        self.episodes = 0
        self.jobs = JobStates(bus)
        self.done_jobs: set[str] = set()  # finished here (or failed): never joined again
        self._resume: dict[str, _Resume] = {}
        self._jitter = random.Random(self.run_id)
        self.timing = TimeShares()  # over every job this actor served
        self._log_lock = threading.Lock()  # the log is read on the bus's query thread

    def run(self, stop: threading.Event, max_jobs: int | None = None) -> None:
        """Serve jobs until ``stop`` is set (or ``max_jobs`` jobs are finished)."""
        log_handle = self.bus.serve(
            keys.episode_log("*", self.options.actor_id), self._answer_episode_log
        )
        try:
            serve_jobs(
                self.bus, "actor", self.options.actor_id, stop,
                lambda spec: self.run_job(spec, stop),
                max_jobs=max_jobs, idle_poll_s=self.options.idle_poll_s, choose=self.choose,
            )  # fmt: skip
        finally:
            log_handle.close()
            self.jobs.close()

    def _answer_episode_log(self, selector: str) -> list[tuple[str, bytes]]:
        """Every summary kept for the job the query names (or for every job, on ``*``)."""
        wanted = keys.job_in_query(selector)
        replies = []
        with self._log_lock:
            for job_id, resume in list(self._resume.items()):  # one atomic copy
                if wanted in ("*", job_id):
                    key = keys.episode_log(job_id, self.options.actor_id)
                    replies.extend((key, payload) for payload in resume.episode_log)
        return replies

    def log_episode(self, resume: _Resume, payload: bytes) -> None:
        with self._log_lock:
            resume.episode_log.append(payload)

    def joinable(self, specs: list[JobSpec]) -> list[JobSpec]:
        """The active jobs this actor may serve: a learner reports on them, none has ended,
        and this actor has not finished them."""
        return [s for s in specs if s.job_id not in self.done_jobs and self.jobs.serving(s.job_id)]

    def choose(self, specs: list[JobSpec]) -> JobSpec | None:
        """The pool rule for an idle actor (``pool.neediest_job``), over one liveliness query."""
        candidates = self.joinable(specs)
        if not candidates:
            return None
        return neediest_job(candidates, actor_members(self.bus))

    def run_job(self, spec: JobSpec, stop: threading.Event) -> bool:
        """Serve one job until it ends (False) or until this actor leaves it for the pool
        (True: it may take the job again later)."""
        left = False
        try:
            left = self._serve(spec, stop)
        finally:
            if not left:
                self.done_jobs.add(spec.job_id)
        return left

    def _serve(self, spec: JobSpec, stop: threading.Event) -> bool:
        experiment = parse_experiment(spec.experiment)
        job_id = spec.job_id
        with contextlib.ExitStack() as handles:  # every handle closed, on any way out

            def opened(handle: _Handle) -> _Handle:
                handles.callback(handle.close)
                return handle

            member = opened(self.bus.declare_alive(job_member_key(job_id, self.options.actor_id)))
            peers = opened(JobPeers(self.bus, job_id))  # this actor's token among them
            if peers.count() > experiment.actors.count:
                # Another actor joined at the same moment: the later one backs off, and a short
                # random wait keeps two that keep meeting from backing off in step.
                member.close()
                log.info("actor %s: job %s is full, backing off", self.options.actor_id, job_id)
                stop.wait(self._jitter.uniform(0.1, 1.0))
                return True

            resume = self._resume.setdefault(job_id, _Resume())
            events = opened(JobEvents(self.bus, job_id, resume.drops))
            follower = opened(WeightsFollower(self.bus, job_id, resume.drops))
            transitions = opened(self.bus.publisher(
                keys.transitions(job_id, self.options.actor_id), qos.EXPERIENCE
            ))  # fmt: skip
            episodes = opened(
                self.bus.publisher(keys.episodes(job_id, self.options.actor_id), qos.REPORTS)
            )
            stats = opened(self.bus.publisher(
                keys.stats(job_id, "actor", self.options.actor_id), qos.REPORTS
            ))  # fmt: skip
            log.info("actor %s joins job %s", self.options.actor_id, job_id)
            follower.require(self.options.weights_timeout_s)
            if not transitions.wait_for_subscribers(self.options.subscriber_wait_s):
                raise BusTimeout(f"no learner subscribed to job {job_id}")
            run = _JobRun(self, experiment, job_id, events, follower, peers, transitions, episodes,
                          stats, resume)  # fmt: skip
            before = self.timing.copy()
            try:
                return run.loop(stop)
            finally:
                log.info("actor %s on job %s, time spent: %s", self.options.actor_id, job_id,
                         self.timing.since(before).summary())  # fmt: skip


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
        peers: JobPeers,
        transitions: Publisher,
        episodes: Publisher,
        stats: Publisher,
        resume: _Resume,
    ) -> None:
        self.actor, self.job_id, self.events, self.follower = actor, job_id, events, follower
        self.peers = peers
        self.transitions, self.episodes, self.stats = transitions, episodes, stats
        self.next_stats = 0.0  # the first report goes out at the first step
        self.limits = experiment.actors
        self.task = get_task(experiment.task)
        self.env = self.task.make_env(**experiment.task_args)
        self.budget_steps = experiment.budget.env_steps
        entropy = [experiment.seed, zlib.crc32(actor.run_id.encode())]
        if resume.joins:  # a rejoin plays new episodes, not the first join's again
            entropy.append(resume.joins)
        resume.joins += 1
        seed_seq = np.random.SeedSequence(entropy)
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
        set_progress = getattr(self.env.unwrapped, "set_training_progress", None)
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
            log.info("actor %s: job %s is over its %d actors, leaving",
                     actor_id, self.job_id, self.limits.count)  # fmt: skip
            return True
        if spare_actors(self.job_id, self.limits, members) == 0:
            return False
        others = [
            s for s in self.actor.joinable(fetch_active_jobs(self.actor.bus))
            if s.job_id != self.job_id
        ]  # fmt: skip
        if should_make_room(actor_id, self.job_id, self.limits, members, others):
            log.info("actor %s leaves job %s for a job below its minimum", actor_id, self.job_id)
            return True
        return False

    def loop(self, stop: threading.Event) -> bool:
        """Act until the job ends or ``stop`` (False), or until the pool moves this actor to
        another job (True)."""
        obs, _ = self.env.reset(seed=self.env_seed)
        episode_id, step_index, episode_return = self.resume.episode_id, 0, 0.0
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
            if time.monotonic() >= self.next_stats:
                self._report_stats()
            polled = clock()
            # The bus's share of this stretch is what the wait for the next version did not take.
            timing.add("bus", polled - started - (timing.seconds["wait"] - waited))
            action, logp = self.policy.select_action(np.asarray(obs, np.float32), self.rng)
            clip = getattr(self.policy, "clip_action", None)
            env_action = clip(action) if clip is not None else action
            acted = clock()
            timing.add("policy", acted - polled)
            next_obs, reward, terminated, truncated, info = self.env.step(env_action)
            stepped = clock()
            timing.add("env", stepped - acted)
            reward = float(reward)
            self.writer.add(
                obs, action, reward, next_obs, terminated, truncated,
                episode_id, step_index, self.version, logp=logp,
            )  # fmt: skip
            self.rows_at_version += 1
            self.actor.env_steps += 1
            episode_return += reward
            step_index += 1
            recorded = clock()
            timing.add("record", recorded - stepped)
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
                shipped = clock()
                timing.add("bus", shipped - recorded)
                obs, _ = self.env.reset()
                timing.add("env", clock() - shipped)
            else:
                timing.add("bus", clock() - recorded)
                obs = next_obs
        self._ship()
        self._report_stats()
        self.env.close()
        # A cut episode's id is not reused: a rejoin starts a new episode.
        self.resume.seq, self.resume.episode_seq = self.seq, self.episode_seq
        self.resume.episode_id = episode_id + 1 if step_index else episode_id
        return left

    def _report_stats(self) -> None:
        self.next_stats = time.monotonic() + self.actor.options.stats_period_s
        report = ServiceStats(
            job_id=self.job_id, role="actor", instance_id=self.actor.options.actor_id,
            seq=self.resume.stats_seq, dropped=self.resume.drops.by_channel(),
            episodes_sent=self.episode_seq,
        )  # fmt: skip
        self.stats.put(encode_message(report))
        self.resume.stats_seq += 1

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
        payload = encode_message(summary)
        self.episodes.put(payload)
        self.actor.log_episode(self.resume, payload)
        self.episode_seq += 1
        self.actor.episodes += 1
