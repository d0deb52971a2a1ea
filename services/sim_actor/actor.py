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

This module joins and leaves jobs; the run on one job is ``job_run.py``.
"""

from __future__ import annotations

import contextlib
import logging
import random
import threading
import uuid
from dataclasses import dataclass
from typing import Protocol, TypeVar

from services.common.jobs import JobEvents, serve_jobs
from services.common.weights import WeightsFollower
from services.sim_actor.job_run import EPISODE_LOG_LENGTH, JobResume, JobRun
from services.sim_actor.pool import JobPeers, JobStates, actor_members, neediest_job
from services.sim_actor.timing import TimeShares
from shared.bus import keys, qos
from shared.bus.interface import Bus, BusTimeout
from shared.bus.messages import JobSpec
from shared.experiment import parse_experiment

__all__ = ["EPISODE_LOG_LENGTH", "ActorOptions", "SimActor", "job_member_key"]

log = logging.getLogger(__name__)

# The names the per-job run had when it lived here (tests reach into both).
_JobRun = JobRun
_Resume = JobResume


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
        self._resume: dict[str, JobResume] = {}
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
                self.bus,
                "actor",
                self.options.actor_id,
                stop,
                lambda spec: self.run_job(spec, stop),
                max_jobs=max_jobs,
                idle_poll_s=self.options.idle_poll_s,
                choose=self.choose,
            )
        finally:
            log_handle.close()
            self.jobs.close()

    def _answer_episode_log(self, selector: str) -> list[tuple[str, bytes]]:
        """Every summary kept for the job the query names (or for every job, on ``*``)."""
        wanted = keys.job_in_query(selector)
        replies: list[tuple[str, bytes]] = []
        with self._log_lock:
            for job_id, resume in list(self._resume.items()):  # one atomic copy
                if wanted in ("*", job_id):
                    key = keys.episode_log(job_id, self.options.actor_id)
                    replies.extend((key, payload) for payload in resume.episode_log)
        return replies

    def log_episode(self, resume: JobResume, payload: bytes) -> None:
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

            resume = self._resume.setdefault(job_id, JobResume())
            events = opened(JobEvents(self.bus, job_id, resume.drops))
            follower = opened(WeightsFollower(self.bus, job_id, resume.drops))
            transitions = opened(
                self.bus.publisher(keys.transitions(job_id, self.options.actor_id), qos.EXPERIENCE)
            )
            episodes = opened(
                self.bus.publisher(keys.episodes(job_id, self.options.actor_id), qos.REPORTS)
            )
            stats = opened(
                self.bus.publisher(keys.stats(job_id, "actor", self.options.actor_id), qos.REPORTS)
            )
            log.info("actor %s joins job %s", self.options.actor_id, job_id)
            follower.require(self.options.weights_timeout_s)
            if not transitions.wait_for_subscribers(self.options.subscriber_wait_s):
                raise BusTimeout(f"no learner subscribed to job {job_id}")
            run = JobRun(
                self,
                experiment,
                job_id,
                events,
                follower,
                peers,
                transitions,
                episodes,
                stats,
                resume,
            )
            before = self.timing.copy()
            try:
                return run.loop(stop)
            finally:
                log.info(
                    "actor %s on job %s, time spent: %s",
                    self.options.actor_id,
                    job_id,
                    self.timing.since(before).summary(),
                )


def job_member_key(job_id: str, actor_id: str) -> str:
    return keys.job_member(job_id, "actor", actor_id)
