"""The actor pool: which active job an actor serves, and when it makes room for a needier one.

Every job asks for ``actors.min`` to ``actors.count`` actors. A job's actors are the holders of
its ``jobs/<job>/members/actor/*`` liveliness tokens, so one liveliness query over every job
counts them all. The rule, applied by each actor on its own (there is no coordinator):

- an idle actor joins the job furthest below its minimum, else the one furthest below its
  maximum, ties to the oldest; a job at its maximum takes no more actors;
- an actor whose job has more than its minimum leaves it for a job below its minimum. Only the
  last actors of the job in id order leave, as many as are spare and needed, so that actors
  checking at the same moment do not all leave at once;
- a job holding more than its maximum (two actors joined at once) sheds its last actors in id
  order.

The pool only counts jobs a learner works on (:class:`JobStates`): a queued job with no learner
yet would hold actors idle until their weights wait runs out, and a job whose learner reported
the end (``done``, ``failed``, ``stopped``) stays active at the API until its final match.
An actor serving a job counts the job's actors with :class:`JobPeers`, a liveliness watch.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterable, Sequence

from services.common.jobs import MemberCheck
from shared.bus import keys
from shared.bus.codec import DecodeError
from shared.bus.inbox import Inbox
from shared.bus.interface import Bus
from shared.bus.messages import JobSpec, LearnerStatus, decode_message
from shared.experiment import ActorsSection

ENDED_STATES = ("done", "failed", "stopped")


def actor_limits(spec: JobSpec) -> ActorsSection:
    """The job's ``[actors]`` section (min, count) with the experiment defaults."""
    return ActorsSection.model_validate(spec.experiment.get("actors", {}))


def actor_members(bus: Bus, timeout: float = 0.5) -> dict[str, list[str]]:
    """Actor ids per job, sorted, from one liveliness query over every job's membership."""
    members: dict[str, list[str]] = {}
    for key in bus.alive(keys.job_member("*", "actor", "*"), timeout):
        try:
            job_id, _, actor_id = keys.parse_member(key)
        except ValueError:
            continue
        members.setdefault(job_id, []).append(actor_id)
    return {job_id: sorted(ids) for job_id, ids in members.items()}


def neediest_job(specs: Sequence[JobSpec], members: dict[str, list[str]]) -> JobSpec | None:
    """The job an idle actor joins: furthest below its minimum, else furthest below its
    maximum, ties to the oldest (``specs`` come oldest first); None if every job is full."""
    best: JobSpec | None = None
    best_need = (0, 0)
    for spec in specs:
        limits = actor_limits(spec)
        n = len(members.get(spec.job_id, ()))
        need = (max(0, limits.min - n), limits.count - n)
        if need[1] > 0 and need > best_need:  # strictly greater: the oldest wins a tie
            best, best_need = spec, need
    return best


def should_leave_for_cap(
    actor_id: str, job_id: str, limits: ActorsSection, members: dict[str, list[str]]
) -> bool:
    """True if the job holds more than its maximum and this actor is one of the extra ones."""
    own = members.get(job_id, [])
    return actor_id in own and own.index(actor_id) >= limits.count


def spare_actors(job_id: str, limits: ActorsSection, members: dict[str, list[str]]) -> int:
    """How many of the job's actors it could give up and stay at its minimum."""
    return max(0, len(members.get(job_id, ())) - limits.min)


def should_make_room(
    actor_id: str,
    job_id: str,
    limits: ActorsSection,
    members: dict[str, list[str]],
    others: Iterable[JobSpec],
) -> bool:
    """True if this actor should leave ``job_id`` for another job that is below its minimum."""
    own = members.get(job_id, [])
    spare = spare_actors(job_id, limits, members)
    if actor_id not in own or spare == 0:
        return False
    wanted = sum(
        max(0, actor_limits(spec).min - len(members.get(spec.job_id, ())))
        for spec in others
        if spec.job_id != job_id
    )
    leaving = min(spare, wanted)
    return leaving > 0 and own.index(actor_id) >= len(own) - leaving


class JobStates:
    """Each job's learner state as its status stream last said (at least once a second)."""

    def __init__(self, bus: Bus, fresh_s: float = 5.0) -> None:
        self.fresh_s = fresh_s
        self._bus = bus
        self._state: dict[str, tuple[str, float]] = {}  # job id -> (state, when heard)
        self._learners: dict[str, MemberCheck] = {}  # job id -> who may report on it
        self._inbox = Inbox(256)
        self._handle = bus.subscribe_inbox(keys.status("*"), self._inbox)

    def serving(self, job_id: str) -> bool:
        """True if a learner works on the job: it spoke within ``fresh_s`` and has not ended."""
        now = time.monotonic()
        for _, payload in self._inbox.drain():
            try:
                status = decode_message(payload, expected=LearnerStatus)
            except DecodeError:
                continue  # the job's own followers count drops; this view only filters
            check = self._learners.get(status.job_id)
            if check is None:
                check = self._learners[status.job_id] = MemberCheck(self._bus, status.job_id)
            if not check(status.learner_id):
                continue  # a forged status must not keep actors off a job (or lure them on)
            self._state[status.job_id] = (status.state, now)
        state, heard = self._state.get(job_id, ("", -math.inf))
        return state not in ENDED_STATES and now - heard <= self.fresh_s

    def close(self) -> None:
        self._handle.close()


class JobPeers:
    """The actors serving a job, kept current by a liveliness watch: the bus pushes every join
    and leave, so an on-policy quota (set at every new version) costs no round trip to the
    router. A snapshot at the start covers buses that do not replay the tokens already there;
    it never overrides what the watch has reported on."""

    def __init__(self, bus: Bus, job_id: str) -> None:
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._reported: set[str] = set()  # keys the watch has reported on
        key = keys.job_member(job_id, "actor", "*")
        self._handle = bus.watch_alive(key, self._on_change)
        for member in bus.alive(key, 0.5):
            with self._lock:
                if member not in self._reported:
                    self._alive.add(member)

    def _on_change(self, member: str, alive: bool) -> None:  # on a transport thread
        with self._lock:
            self._reported.add(member)
            if alive:
                self._alive.add(member)
            else:
                self._alive.discard(member)

    def count(self) -> int:
        with self._lock:
            return len(self._alive)

    def close(self) -> None:
        self._handle.close()
