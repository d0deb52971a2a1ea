"""The bus side of the API: records what services report, answers for active jobs, sends control.

Bus callbacks only copy samples into an :class:`Inbox`; one worker thread decodes and records
them, so a slow disk never stalls zenoh's receive thread. A message that fails to decode is
counted under its drop reason for its job and the worker goes on with the next one.

Its parts: who is on each job (``members.py``), the deadlines the API holds the services to
(``deadlines.py``), and what it takes from the services' logs after a restart (``backfill.py``).
"""

from __future__ import annotations

import collections
import logging
import threading
import time

from services.api.backfill import Backfill
from services.api.deadlines import Deadlines, DeadlineWatch
from services.api.members import MEMBERS_KEY, Members
from services.api.store import Store
from shared.bus import keys, qos
from shared.bus.codec import DecodeError
from shared.bus.inbox import Inbox, SequenceTracker
from shared.bus.interface import Bus, Handle
from shared.bus.messages import (
    Control,
    EpisodeSummary,
    Evaluation,
    JobSpec,
    LearnerStatus,
    ServiceStats,
    decode_message,
    encode_message,
    spec_problem,
)

__all__ = ["COUNTED_CHANNELS", "MEMBERS_KEY", "UNKNOWN_JOB", "Bridge", "Deadlines"]

log = logging.getLogger(__name__)

UNKNOWN_JOB = "_unknown"
# Key segment after the job id -> the message type expected there.
_EXPECTED = {
    "episodes": EpisodeSummary,
    "status": LearnerStatus,
    "evaluations": Evaluation,
    "stats": ServiceStats,
}
# The channels each role is the counting receiver of, in a job's drop total: a message that
# several services receive is counted once, by one of them. The learner reports only its own
# channels in its status; the API counts episodes, status, evaluations and stats itself.
COUNTED_CHANNELS = {"evaluator": ("weights",), "actor": ()}

_Message = EpisodeSummary | LearnerStatus | Evaluation | ServiceStats
_DEFAULT_DEADLINES = Deadlines()  # frozen: one instance serves every bridge


class Bridge:
    """Wires ``bus`` to ``store``; ``start`` declares everything, ``stop`` undeclares it."""

    def __init__(
        self,
        bus: Bus,
        store: Store,
        inbox_capacity: int = 10_000,
        control_wait_s: float = 0.5,
        deadlines: Deadlines = _DEFAULT_DEADLINES,
    ) -> None:
        self.bus, self.store = bus, store
        self.control_wait_s = control_wait_s  # how long a control put waits for a subscriber
        self._next_watch = 0.0
        self._pending_drops: dict[str, collections.Counter[str]] = collections.defaultdict(
            collections.Counter
        )  # counted here, not yet written to the store
        self._inbox = Inbox(inbox_capacity)
        self._lock = threading.Lock()
        self._progress = threading.Condition(self._lock)
        self._offered = 0  # samples queued, and samples handled, for flush()
        self._handled = 0
        self._sequences: dict[str, SequenceTracker] = collections.defaultdict(SequenceTracker)
        self._handles: list[Handle] = []
        self._stopping = threading.Event()
        self._worker: threading.Thread | None = None
        self._members = Members(bus)
        self._backfill = Backfill(bus, store, self._members, self._count, self._stopping)
        self._deadlines = DeadlineWatch(
            store,
            deadlines,
            lambda job_id: self.members(job_id)["evaluator"],
            self.send_control,
            self.backfill_final,
        )

    @property
    def deadlines(self) -> Deadlines:
        return self._deadlines.deadlines

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> None:
        if self._worker is not None:
            raise RuntimeError("bridge already started")
        self._stopping.clear()
        self._worker = threading.Thread(target=self._work, name="api-bridge", daemon=True)
        self._worker.start()
        try:
            self._declare()
        except BaseException:
            self.stop()
            raise

    def _declare(self) -> None:
        for key in (keys.episodes("*"), keys.status("*"), keys.evaluations("*"), keys.stats()):
            self._handles.append(self.bus.subscribe(key, self._on_sample))
        self._handles.append(self._members.declare())
        self._handles.append(self.bus.serve(keys.jobs_active(), self._answer_active))
        threading.Thread(target=self._backfill.run, name="api-backfill", daemon=True).start()

    def stop(self, timeout: float = 5.0) -> None:
        for handle in reversed(self._handles):
            handle.close()
        self._handles.clear()
        self._stopping.set()
        if self._worker is not None:
            self._worker.join(timeout)
            self._worker = None
        self._flush_drops()

    @property
    def running(self) -> bool:
        return self._worker is not None and self._worker.is_alive()

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until every sample received so far has been recorded (for tests and shutdown)."""
        with self._progress:
            target = self._offered
            return self._progress.wait_for(lambda: self._handled >= target, timeout)

    # -- what the routes read ----------------------------------------------------------------
    def members(self, job_id: str) -> dict[str, list[str]]:
        """Instance ids holding a membership token for ``job_id``, by role."""
        return self._members.of_job(job_id)

    def dropped(self, job_id: str) -> dict[str, int]:
        """Drops counted here for ``job_id`` and not yet in the store (``Store.dropped_total``
        has the rest): decode failures, overflow, sequence gaps and repeats."""
        with self._lock:
            return {r: n for r, n in self._pending_drops.get(job_id, {}).items() if n}

    def dropped_total(self, job_id: str) -> dict[str, int]:
        """The job's drops, each message once: what the store holds plus what is pending."""
        total = collections.Counter(self.store.dropped_total(job_id))
        total.update(self.dropped(job_id))
        return dict(sorted(total.items()))

    def queue_depth(self) -> int:
        return len(self._inbox)

    # -- control ---------------------------------------------------------------------------
    def send_control(self, control: Control, wait_s: float | None = None) -> bool:
        """Publish a control message; False if no subscriber matched within ``wait_s``
        (``control_wait_s`` by default).

        A service that misses a start still finds the job through the ``jobs/active`` queryable.
        """
        try:
            publisher = self.bus.publisher(keys.control(control.job_id), qos.CONTROL)
            try:
                matched = publisher.wait_for_subscribers(
                    self.control_wait_s if wait_s is None else wait_s
                )
                publisher.put(encode_message(control))
                return matched
            finally:
                publisher.close()
        except Exception:  # the job is stored either way; the bus must not fail the request
            log.exception("could not publish %s for job %s", control.command, control.job_id)
            return False

    # -- after a restart, and the deadlines ---------------------------------------------------
    def backfill(self, timeout: float = 5.0, job_ids: list[str] | None = None) -> int:
        """Ask every actor for the episodes it sent on the live jobs and record those missing
        (those sent while this API was down); see :meth:`Backfill.episodes`. Returns how many
        episodes were added."""
        return self._backfill.episodes(timeout, job_ids)

    def backfill_final(self, job_id: str, timeout: float = 2.0) -> bool:
        """Take a job's final evaluation from the evaluators' logs if it has none yet (it was
        published while this API was down); True if one was recorded."""
        return self._backfill.final(job_id, timeout)

    def watch(self, now: float | None = None) -> None:
        """End the jobs that wait past a deadline (``Deadlines``): a stop no learner confirmed,
        and a final evaluation that no evaluator is there to play or that never came. Each is
        closed with a message that says why, and a ``control stop`` tells the services."""
        self._deadlines.watch(now)

    # -- bus callbacks: copy and return ------------------------------------------------------
    def _on_sample(self, key: str, payload: bytes) -> None:
        if self._inbox.offer(key, payload):
            with self._progress:
                self._offered += 1
        else:
            self._count(_job_of(key), "overflow")

    def _answer_active(self, selector: str) -> list[tuple[str, bytes]]:
        """One reply per active job. A job whose spec cannot travel (stored before the API
        checked specs, or by another writer) is left out, counted, and failed, so that it
        never hides the other jobs from every service."""
        replies = []
        for job in self.store.active_jobs():
            problem = spec_problem(job.spec, "experiment")
            try:
                if problem is None:
                    replies.append((keys.jobs_active(), encode_message(JobSpec(job.id, job.spec))))
                    continue
            except (OverflowError, TypeError, ValueError) as exc:
                problem = f"{type(exc).__name__}: {exc}"
            self._count(job.id, "schema")
            log.error("job %s cannot be listed on the bus, failing it: %s", job.id, problem)
            self.store.end_job(job.id, "failed", f"its spec cannot travel on the bus: {problem}")
        return replies

    # -- the worker ------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            if time.monotonic() >= self._next_watch:
                self._next_watch = time.monotonic() + self.deadlines.check_every_s
                try:
                    self.watch()
                    self._flush_drops()
                except Exception:  # the deadlines are retried at the next check
                    log.exception("checking the jobs' deadlines failed")
            item = self._inbox.take(timeout=0.1)
            if item is None:
                if self._stopping.is_set():
                    return
                continue
            key, payload = item
            try:
                self._record(key, payload)
            except DecodeError as exc:
                self._count(_job_of(key), exc.reason)
                log.debug("dropped a sample on %s: %s", key, exc)
            except Exception:  # a bad message must never end the worker
                self._count(_job_of(key), "internal")
                log.exception("recording a sample on %s failed", key)
            finally:
                with self._progress:
                    self._handled += 1
                    self._progress.notify_all()

    def _record(self, key: str, payload: bytes) -> None:
        job_id = _job_of(key)
        parts = key.split("/")
        expected = _EXPECTED.get(parts[4]) if len(parts) > 4 else None
        if expected is None:
            raise DecodeError("schema", f"no message expected on {key}")
        message = decode_message(payload, expected)
        if message.job_id != job_id:
            raise DecodeError("foreign", f"message for job {message.job_id!r} on {key}")
        sender = self._sender(job_id, key, message)
        if self._fresh(job_id, sender, message) and not self._store_message(job_id, message):
            raise DecodeError("foreign", f"job {job_id!r} is not known here")

    def _sender(self, job_id: str, key: str, message: _Message) -> str:
        """The stream ``message`` is numbered in, once it is checked to come from whom its key
        says; ``DecodeError("sender")`` if not."""
        parts = key.split("/")
        if isinstance(message, EpisodeSummary):
            if message.length < 0:
                raise DecodeError("schema", "episode length is negative")
            if parts[-1] != message.actor_id:  # as the learner checks batches
                raise DecodeError("sender", f"actor {message.actor_id!r} on {key}")
            return f"episodes/{message.actor_id}/{message.run_id}"
        if isinstance(message, LearnerStatus):
            # A status decides a job's state: only the job's learner may send one.
            self._members.require_member(job_id, "learner", message.learner_id)
            return f"status/{message.learner_id}"
        if isinstance(message, ServiceStats):
            if parts[-2:] != [message.role, message.instance_id]:
                raise DecodeError("sender", f"{message.role} {message.instance_id!r} on {key}")
            self._members.require_member(job_id, message.role, message.instance_id)
            return f"stats/{message.role}/{message.instance_id}"
        # A final evaluation closes the job: only one of its evaluators may send one.
        self._members.require_member(job_id, "evaluator", message.evaluator_id)
        return f"evaluations/{message.evaluator_id}"

    def _fresh(self, job_id: str, sender: str, message: _Message) -> bool:
        """Track ``message``'s sequence number, counting gaps and repeats; False for a repeat."""
        with self._lock:
            tracker = self._sequences[job_id]
            before = (tracker.gaps, tracker.duplicates)
            fresh = tracker.observe(sender, message.seq)
            if not fresh and isinstance(message, LearnerStatus):
                # A learner restarted under the same id numbers from 0 again: its report
                # still counts.
                tracker.duplicates = before[1]
                tracker.forget(sender)
                fresh = tracker.observe(sender, message.seq)
            pending = self._pending_drops[job_id]
            gap = tracker.gaps > before[0]
            pending["gap"] += tracker.gaps - before[0]
            pending["duplicate"] += tracker.duplicates - before[1]
        if gap and isinstance(message, EpisodeSummary):
            self._backfill.note_gap(job_id)  # the missing summaries are in the actor's log
        return fresh

    def _store_message(self, job_id: str, message: _Message) -> bool:
        """Record ``message``; False if its job is not known here."""
        if isinstance(message, EpisodeSummary):
            return self.store.record_episode(message) or self.store.get_job(job_id) is not None
        if isinstance(message, LearnerStatus):
            return self.store.record_status(message)
        if isinstance(message, Evaluation):
            return self.store.record_evaluation(message)
        if self.store.get_job(job_id) is None:
            return False
        counted: collections.Counter[str] = collections.Counter()
        for channel in COUNTED_CHANNELS[message.role]:
            counted.update(message.dropped.get(channel, {}))
        self.store.record_service_stats(
            job_id,
            message.instance_id,
            message.role,
            message.dropped,
            dict(counted),
            message.episodes_sent,
        )
        return True

    def _flush_drops(self) -> None:
        with self._lock:
            pending = {job: dict(c) for job, c in self._pending_drops.items() if any(c.values())}
            self._pending_drops.clear()
        if pending:
            self.store.add_api_drops(pending)

    def _count(self, job_id: str, reason: str) -> None:
        with self._lock:
            self._pending_drops[job_id][reason] += 1


def _job_of(key: str) -> str:
    try:
        return keys.check_id(keys.job_of(key))
    except ValueError:
        return UNKNOWN_JOB
