"""Several jobs on one pool of actors, on the in-memory bus in one process: the pool rule
(neediest job first, never over a job's maximum) and rebalancing to a job below its minimum."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest
from pydantic import ValidationError

from services.evaluator.service import EvaluatorOptions, EvaluatorService
from services.learner.service import LearnerOptions, LearnerService
from services.sim_actor.actor import ActorOptions, SimActor, _JobRun
from services.sim_actor.pool import JobPeers, actor_members, neediest_job, should_make_room
from shared.bus import keys
from shared.bus.memory import InMemoryBus
from shared.bus.messages import Evaluation, JobSpec, LearnerStatus, decode_message
from shared.experiment import ActorsSection
from tests.fakes import FakeJobSource, tiny_cartpole_experiment


def _wait(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
        time.sleep(0.02)


class Pool:
    """A job source, learners, evaluators and actors on one bus, plus a membership sampler."""

    def __init__(self, tmp_path) -> None:
        self.bus = InMemoryBus()
        self.source = FakeJobSource(self.bus)
        self.tmp_path = tmp_path
        self.stop = threading.Event()
        self.threads: list[threading.Thread] = []
        self.statuses: dict[str, list[LearnerStatus]] = {}
        self.finals: dict[str, Evaluation] = {}
        self.samples: list[dict[str, list[str]]] = []
        self.bus.subscribe(keys.status("*"), self._on_status)
        self.bus.subscribe(keys.evaluations("*"), self._on_evaluation)
        self._sampler = threading.Thread(target=self._sample, daemon=True)
        self._sampler.start()

    def _on_status(self, key: str, payload: bytes) -> None:
        status = decode_message(payload, expected=LearnerStatus)
        self.statuses.setdefault(status.job_id, []).append(status)

    def _on_evaluation(self, key: str, payload: bytes) -> None:
        evaluation = decode_message(payload, expected=Evaluation)
        if evaluation.phase == "final":
            # As the API does: the final match closes the job, so it is no longer active.
            self.finals[evaluation.job_id] = evaluation
            self.source.jobs = [s for s in self.source.jobs if s.job_id != evaluation.job_id]

    def _sample(self) -> None:
        while not self.stop.is_set():
            self.samples.append(actor_members(self.bus))
            time.sleep(0.01)

    def members(self, job_id: str, role: str = "actor") -> list[str]:
        return self.bus.alive(keys.job_member(job_id, role, "*"), 0.5)

    def _start(self, service, **kwargs) -> None:
        thread = threading.Thread(target=service.run, args=(self.stop,), kwargs=kwargs, daemon=True)
        thread.start()
        self.threads.append(thread)

    def learner_and_evaluator(self, name: str, job_id: str) -> None:
        """One learner and one evaluator that take ``job_id`` (started after each other's
        claim, so that two starting at once do not both take the oldest job)."""
        options = LearnerOptions(
            learner_id=f"learner-{name}",
            checkpoint_root=self.tmp_path,
            linger_s=30,
            idle_poll_s=0.2,
        )
        self._start(LearnerService(self.bus, options), max_jobs=1)
        _wait(lambda: self.members(job_id, "learner"), 15, f"a learner on {job_id}")
        evaluator = EvaluatorOptions(evaluator_id=f"evaluator-{name}", idle_poll_s=0.2)
        self._start(EvaluatorService(self.bus, evaluator), max_jobs=1)
        _wait(lambda: self.members(job_id, "evaluator"), 15, f"an evaluator on {job_id}")

    def actors(self, n: int) -> None:
        for index in range(n):
            options = ActorOptions(
                actor_id=f"actor-{index}", sync_wait_s=1.0, idle_poll_s=0.2, pool_check_s=0.5
            )
            self._start(SimActor(self.bus, options))
            time.sleep(0.3)  # actors come up one by one, as on real machines

    def close(self) -> None:
        self.stop.set()
        for thread in [*self.threads, self._sampler]:
            thread.join(timeout=30)
        assert not any(t.is_alive() for t in self.threads), "a service did not finish"


def _lspi_experiment() -> dict:
    return {
        "name": "tiny-lspi",
        "task": "active_sensing",
        "seed": 1,
        "algorithm": {"name": "lspi", "config": {"batch_episodes": 4}},
        "budget": {"env_steps": 1500},
        "actors": {"min": 1, "count": 2, "batch_size": 8},
        "evaluation": {
            "every_updates": 100,
            "episodes": 1,
            "final_episodes": 2,
            "baselines": ["ball"],
        },
        "checkpoint": {"every_updates": 100},
    }


def test_two_jobs_share_one_pool_of_three_actors(tmp_path):
    pool = Pool(tmp_path)
    try:
        # Long enough to overlap the LSPI job however slowly its learner starts (at 4,000
        # steps a loaded machine once saw PPO done before all three actors were ever busy).
        ppo = tiny_cartpole_experiment(
            budget={"env_steps": 8000}, actors={"min": 1, "count": 2, "batch_size": 64}
        )
        pool.source.add("job-ppo", ppo)
        pool.source.add("job-lspi", _lspi_experiment())
        pool.learner_and_evaluator("ppo", "job-ppo")
        pool.learner_and_evaluator("lspi", "job-lspi")
        pool.actors(3)
        _wait(lambda: len(pool.finals) == 2, 90, "both final matches")
    finally:
        pool.close()
    for job_id in ("job-ppo", "job-lspi"):
        assert pool.statuses[job_id][-1].state == "done", job_id
    most = {job: max(len(s.get(job, ())) for s in pool.samples) for job in ("job-ppo", "job-lspi")}
    assert most["job-ppo"] <= 2 and most["job-lspi"] <= 2, most  # never over the count
    assert max(sum(map(len, s.values())) for s in pool.samples) == 3, "the pool was never busy"
    together = [s for s in pool.samples if s.get("job-ppo") and s.get("job-lspi")]
    assert together, "the two jobs never had actors at the same time"
    everyone = {actor for s in pool.samples for ids in s.values() for actor in ids}
    assert everyone == {"actor-0", "actor-1", "actor-2"}


def test_an_actor_moves_to_a_job_below_its_minimum(tmp_path):
    pool = Pool(tmp_path)
    try:
        # Both jobs run on the clock: the first long enough to still run when the second has
        # ended, the second long enough for two actors to reach it (a 2,000-step budget ends in
        # half a second with one actor, before a second one's next pool check).
        first = tiny_cartpole_experiment(
            budget={"env_steps": 10**7, "wall_seconds": 40.0},
            actors={"min": 1, "count": 3, "batch_size": 64},
        )
        pool.source.add("job-1", first)
        pool.learner_and_evaluator("one", "job-1")
        pool.actors(3)
        _wait(lambda: len(pool.members("job-1")) == 3, 15, "three actors on job-1")

        second = tiny_cartpole_experiment(
            name="tiny-2",
            budget={"env_steps": 10**7, "wall_seconds": 8.0},
            actors={"min": 2, "count": 2, "batch_size": 64},
        )
        pool.source.add("job-2", second)
        added = len(pool.samples)
        pool.learner_and_evaluator("two", "job-2")
        _wait(lambda: len(pool.members("job-2")) == 2, 8, "two actors on job-2")
        assert len(pool.members("job-1")) == 1
        _wait(lambda: "job-2" in pool.finals, 60, "job-2's final match")
        # Job-2's actors come back to job-1, which takes up to its maximum again.
        _wait(lambda: len(pool.members("job-1")) == 3, 15, "job-1 back at three actors")
        back = len(pool.samples)
        _wait(lambda: "job-1" in pool.finals, 90, "job-1's final match")
    finally:
        pool.close()
    assert pool.statuses["job-1"][-1].state == "done"
    # The actors that left job-1 and came back went on with their sequence numbers.
    dropped = pool.statuses["job-1"][-1].dropped
    assert "duplicate" not in dropped and "gap" not in dropped, dropped
    assert pool.statuses["job-2"][-1].state == "done"
    during = pool.samples[added:back]
    assert min(len(s.get("job-1", ())) for s in during) >= 1, "job-1 lost all its actors"
    assert max(len(s.get("job-2", ())) for s in pool.samples) == 2


def _spec(job_id: str, minimum: int, count: int) -> JobSpec:
    return JobSpec(job_id=job_id, experiment={"actors": {"min": minimum, "count": count}})


def test_an_actors_share_of_a_version_follows_the_peers_serving_now():
    """The first version comes while peers are still joining. An actor that saw only itself
    when the version came must stop at its share once a peer has joined, or it over-plays
    that version and every later batch of a batch learner starts off its version."""
    bus = InMemoryBus()
    mine = bus.declare_alive(keys.job_member("job-1", "actor", "actor-a"))
    run = object.__new__(_JobRun)  # only the share's state: no env, no follower
    run.peers = JobPeers(bus, "job-1")
    run.quota_amount, run.quota_in_episodes = 4, True
    run.episodes_at_version, run.rows_at_version = 2, 0
    assert not run._quota_reached()  # alone: the whole batch of 4 is its share
    theirs = bus.declare_alive(keys.job_member("job-1", "actor", "actor-b"))
    assert run._quota_reached()  # two serve now: 2 each
    theirs.close()
    assert not run._quota_reached()  # the peer left: its share is this actor's again
    run.peers.close()
    mine.close()


def test_actors_min_is_at_most_count():
    assert ActorsSection().min == 1
    with pytest.raises(ValidationError, match="must not exceed"):
        ActorsSection(min=3, count=2)


def test_pool_rule():
    old, new = _spec("old", 1, 2), _spec("new", 2, 4)
    assert neediest_job([old, new], {}) is new  # furthest below its minimum
    assert neediest_job([old, new], {"new": ["a", "b"]}) is old  # the only one below its minimum
    assert neediest_job([old, new], {"old": ["x"], "new": ["a", "b"]}) is new  # below its maximum
    assert neediest_job([old, new], {"old": ["x"], "new": ["a", "b", "c"]}) is old  # a tie
    assert neediest_job([old], {"old": ["a", "b"]}) is None  # at its maximum
    limits = ActorsSection(min=1, count=3)
    members = {"old": ["a", "b", "c"], "new": []}
    # Two spare, two wanted: the last two in id order leave, the first stays.
    assert [should_make_room(x, "old", limits, members, [new]) for x in "abc"] == [
        False,
        True,
        True,
    ]
    members = {"old": ["a", "b", "c"], "new": ["x"]}
    assert [should_make_room(x, "old", limits, members, [new]) for x in "abc"] == [
        False,
        False,
        True,
    ]
