"""The bus side of the API: records what services report, answers for active jobs, sends control.

Bus callbacks only copy samples into an :class:`Inbox`; one worker thread decodes and records
them, so a slow disk never stalls zenoh's receive thread. A message that fails to decode is
counted under its drop reason for its job and the worker goes on with the next one.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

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

log = logging.getLogger(__name__)

UNKNOWN_JOB = "_unknown"
MEMBERS_KEY = "zenrl/v1/jobs/*/members/**"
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


@dataclass(frozen=True)
class Deadlines:
    """How long the API waits on the services before it ends a job itself (``Bridge.watch``)."""

    stop_grace_s: float = 5.0  # POST /stop: the learner's confirmation, then stopped anyway
    orphan_s: float = 30.0  # learner done and no evaluator on the job this long: done, missing
    final_timeout_s: float = 3600.0  # learner done, an evaluator on it, still no final table
    repeat_stop_for_s: float = 120.0  # after the API ends a job itself, it repeats the stop...
    repeat_stop_every_s: float = 5.0  # ... this often, for a service that was cut off
    check_every_s: float = 1.0


class Bridge:
    """Wires ``bus`` to ``store``; ``start`` declares everything, ``stop`` undeclares it."""

    def __init__(
        self,
        bus: Bus,
        store: Store,
        inbox_capacity: int = 10_000,
        control_wait_s: float = 0.5,
        deadlines: Deadlines = Deadlines(),
    ) -> None:
        self.bus, self.store = bus, store
        self.control_wait_s = control_wait_s  # how long a control put waits for a subscriber
        self.deadlines = deadlines
        self._next_watch = 0.0
        self._no_evaluator_since: dict[str, float] = {}
        self._stops_to_repeat: dict[str, tuple[float, float, Control]] = {}  # (until, last, stop)
        self._gap_jobs: set[str] = set()  # jobs with a gap in an episode stream: backfill them
        self._gap_seen = threading.Event()
        # (job, role) -> instances seen holding the job's token of that role, now or before
        self._members_seen: dict[tuple[str, str], set[str]] = collections.defaultdict(set)
        self._running: dict[str, set[str]] = collections.defaultdict(set)  # role -> alive ids
        self._pending_drops: dict[str, collections.Counter[str]] = collections.defaultdict(
            collections.Counter
        )  # counted here, not yet written to the store
        self._inbox = Inbox(inbox_capacity)
        self._lock = threading.Lock()
        self._progress = threading.Condition(self._lock)
        self._offered = 0  # samples queued, and samples handled, for flush()
        self._handled = 0
        self._sequences: dict[str, SequenceTracker] = collections.defaultdict(SequenceTracker)
        self._members: dict[str, dict[str, set[str]]] = {}
        self._watched: set[str] = set()  # member keys the watcher has reported on
        self._handles: list[Handle] = []
        self._stopping = threading.Event()
        self._worker: threading.Thread | None = None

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
        self._handles.append(self.bus.watch_alive(MEMBERS_KEY, self._on_member))
        # Tokens declared before the watcher may not be replayed by every bus: take a snapshot.
        for key in self.bus.alive(MEMBERS_KEY, timeout=0.5):
            with self._lock:
                if key not in self._watched:
                    self._set_member(key, True)
        self._handles.append(self.bus.serve(keys.jobs_active(), self._answer_active))
        threading.Thread(target=self._backfiller, name="api-backfill", daemon=True).start()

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
        with self._lock:
            roles = self._members.get(job_id, {})
            return {role: sorted(roles.get(role, ())) for role in keys.ROLES}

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

    # -- bus callbacks: copy and return ------------------------------------------------------
    def _on_sample(self, key: str, payload: bytes) -> None:
        if self._inbox.offer(key, payload):
            with self._progress:
                self._offered += 1
        else:
            self._count(_job_of(key), "overflow")

    def _on_member(self, key: str, alive: bool) -> None:
        with self._lock:
            self._watched.add(key)
            self._set_member(key, alive)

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
        if isinstance(message, EpisodeSummary):
            if message.length < 0:
                raise DecodeError("schema", "episode length is negative")
            if parts[-1] != message.actor_id:  # as the learner checks batches
                raise DecodeError("sender", f"actor {message.actor_id!r} on {key}")
            sender = f"episodes/{message.actor_id}/{message.run_id}"
        elif isinstance(message, LearnerStatus):
            # A status decides a job's state: only the job's learner may send one.
            self._require_member(job_id, "learner", message.learner_id)
            sender = f"status/{message.learner_id}"
        elif isinstance(message, ServiceStats):
            if parts[-2:] != [message.role, message.instance_id]:
                raise DecodeError("sender", f"{message.role} {message.instance_id!r} on {key}")
            self._require_member(job_id, message.role, message.instance_id)
            sender = f"stats/{message.role}/{message.instance_id}"
        else:
            # A final evaluation closes the job: only one of its evaluators may send one.
            self._require_member(job_id, "evaluator", message.evaluator_id)
            sender = f"evaluations/{message.evaluator_id}"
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
            if tracker.gaps > before[0] and isinstance(message, EpisodeSummary):
                self._gap_jobs.add(job_id)  # the missing summaries are in the actor's log
                self._gap_seen.set()
            pending["gap"] += tracker.gaps - before[0]
            pending["duplicate"] += tracker.duplicates - before[1]
        if not fresh:
            return
        if isinstance(message, EpisodeSummary):
            known = self.store.record_episode(message) or self.store.get_job(job_id) is not None
        elif isinstance(message, LearnerStatus):
            known = self.store.record_status(message)
        elif isinstance(message, ServiceStats):
            known = self.store.get_job(job_id) is not None
            if known:
                counted = collections.Counter()
                for channel in COUNTED_CHANNELS[message.role]:
                    counted.update(message.dropped.get(channel, {}))
                self.store.record_service_stats(
                    job_id, message.instance_id, message.role, message.dropped, dict(counted),
                    message.episodes_sent,
                )  # fmt: skip
        else:
            known = self.store.record_evaluation(message)
        if not known:
            raise DecodeError("foreign", f"job {job_id!r} is not known here")

    def _require_running(self, role: str, instance_id: str) -> None:
        """``DecodeError("sender")`` unless ``instance_id`` runs as ``role`` now (holds its
        ``alive`` token): a log answered from elsewhere must not write into a job's record."""
        self._require_token(self._running[role], instance_id, lambda: keys.alive(role, instance_id),
                            f"no {role} {instance_id!r} is running")  # fmt: skip

    def _require_member(self, job_id: str, role: str, instance_id: str) -> None:
        """``DecodeError("sender")`` unless ``instance_id`` holds (or held) the job's token of
        ``role``: seen by the watch, or found by one liveliness query."""
        self._require_token(
            self._members_seen[(job_id, role)], instance_id,
            lambda: keys.job_member(job_id, role, instance_id),
            f"{instance_id!r} holds no {role} token of job {job_id!r}",
        )  # fmt: skip

    def _require_token(self, seen: set[str], instance_id: str, key: Callable[[], str],
                       refusal: str) -> None:  # fmt: skip
        """Pass if ``instance_id`` is in ``seen`` or its token ``key()`` is held now (then it is
        kept in ``seen``); else ``DecodeError("sender", refusal)``."""
        with self._lock:
            if instance_id in seen:
                return
        try:
            held = bool(self.bus.alive(key(), timeout=0.5))
        except ValueError:  # not an id a key can hold
            held = False
        if not held:
            raise DecodeError("sender", refusal)
        with self._lock:
            seen.add(instance_id)

    # -- after a restart ---------------------------------------------------------------------
    def _backfiller(self) -> None:
        """Backfill every live job once at start (this API may have restarted), then each job
        whose episode stream shows a gap (the router or a link was down), at most every
        ``BACKFILL_EVERY_S``."""
        job_ids: list[str] | None = None  # None: every active job
        while not self._stopping.is_set():
            try:
                self.backfill(job_ids=job_ids)
            except Exception:  # e.g. the store closed under it at shutdown: nothing to lose
                if not self._stopping.is_set():
                    log.exception("backfilling the curves failed")
            while not self._gap_seen.wait(1.0):
                if self._stopping.is_set():
                    return
            self._stopping.wait(self.BACKFILL_EVERY_S)  # one query for a burst of gaps
            with self._lock:
                job_ids, self._gap_jobs = sorted(self._gap_jobs), set()
                self._gap_seen.clear()

    BACKFILL_EVERY_S = 2.0  # a burst of gaps (a router restart) costs one query per job

    def backfill(self, timeout: float = 5.0, job_ids: list[str] | None = None) -> int:
        """Ask every actor for the episodes it sent on the live jobs and record those missing
        (those sent while this API was down). Repeats are ignored by the store's key; the
        replies bypass the sequence tracker, as old numbers would look like duplicates.
        Returns how many episodes were added."""
        added = 0
        for job in self.store.active_jobs():
            if job_ids is not None and job.id not in job_ids:
                continue
            try:
                replies = self.bus.query(keys.episode_log(job.id, "*"), timeout)
            except Exception:
                log.exception("backfilling job %s failed", job.id)
                continue
            for key, payload in replies:
                try:
                    message = decode_message(payload, expected=EpisodeSummary)
                    if message.job_id != job.id or key.rsplit("/", 1)[-1] != message.actor_id:
                        raise DecodeError("sender", f"{message.actor_id!r} on {key}")
                    self._require_running("actor", message.actor_id)
                except DecodeError as exc:
                    self._count(job.id, exc.reason)
                    continue
                added += int(self.store.record_episode(message))
            if job_ids is None or job.learner_state == "done":
                self.backfill_final(job.id, timeout)
        if added:
            log.info("backfilled %d episodes sent while the API was down", added)
        return added

    def backfill_final(self, job_id: str, timeout: float = 2.0) -> bool:
        """Take a job's final evaluation from the evaluators' logs if it has none yet (it was
        published while this API was down); True if one was recorded."""
        job = self.store.get_job(job_id)
        if job is None or job.final_evaluation is not None:
            return False
        for key, payload in self.bus.query(keys.evaluation_log(job_id, "*"), timeout):
            try:
                message = decode_message(payload, expected=Evaluation)
                if message.job_id != job_id or key.rsplit("/", 1)[-1] != message.evaluator_id:
                    raise DecodeError("sender", f"{message.evaluator_id!r} on {key}")
                self._require_running("evaluator", message.evaluator_id)
            except DecodeError as exc:
                self._count(job_id, exc.reason)
                continue
            if message.phase == "final" and self.store.record_evaluation(message):
                log.info("job %s: took its final evaluation from %s's log", job_id,
                         message.evaluator_id)  # fmt: skip
                return True
        return False

    # -- deadlines -------------------------------------------------------------------------
    def watch(self, now: float | None = None) -> None:
        """End the jobs that wait past a deadline (``Deadlines``): a stop no learner confirmed,
        and a final evaluation that no evaluator is there to play or that never came. Each is
        closed with a message that says why, and a ``control stop`` tells the services."""
        wall = time.time() if now is None else now
        clock = time.monotonic() if now is None else now
        self._repeat_stops(clock)
        for job in self.store.overdue_stops(self.deadlines.stop_grace_s, wall):
            self._close(job.id, "stopped", f"stopped by the API: the learner did not confirm "
                        f"within {self.deadlines.stop_grace_s:.0f} s", clock)  # fmt: skip
        awaiting = self.store.awaiting_final()
        for job_id in set(self._no_evaluator_since) - {job.id for job in awaiting}:
            del self._no_evaluator_since[job_id]  # it ended some other way
        for job in awaiting:
            if self.members(job.id)["evaluator"]:
                self._no_evaluator_since.pop(job.id, None)
            else:
                self._no_evaluator_since.setdefault(job.id, clock)
            orphaned = clock - self._no_evaluator_since.get(job.id, clock)
            waited = wall - (job.learner_done_at or wall)
            if orphaned >= self.deadlines.orphan_s and self.backfill_final(job.id, 1.0):
                continue  # it was played, and went out while this API was away
            version = int(job.metrics.get("final/weights_version") or job.weights_version)
            if orphaned >= self.deadlines.orphan_s:
                why = f"no evaluator took the job within {self.deadlines.orphan_s:.0f} s"
            elif waited >= self.deadlines.final_timeout_s:
                why = f"none came within {self.deadlines.final_timeout_s:.0f} s"
            else:
                continue
            self._close(job.id, "done", f"final evaluation missing: {why}; the final weights "
                        f"(version {version}) are in the learner's checkpoints", clock)  # fmt: skip
            self._no_evaluator_since.pop(job.id, None)

    def _close(self, job_id: str, state: str, message: str, clock: float) -> None:
        log.warning("job %s: %s", job_id, message)
        self.store.end_job(job_id, state, message)
        stop = Control(job_id=job_id, command="stop", reason=message)
        self.send_control(stop)
        # A service cut off just now (hung, or its link down) would miss that one stop and work
        # on a job that is over, holding back the next: say it again for a while.
        self._stops_to_repeat[job_id] = (clock + self.deadlines.repeat_stop_for_s, clock, stop)

    def _repeat_stops(self, clock: float) -> None:
        for job_id, (until, last, stop) in list(self._stops_to_repeat.items()):
            if clock >= until:
                del self._stops_to_repeat[job_id]
            elif clock - last >= self.deadlines.repeat_stop_every_s:
                self._stops_to_repeat[job_id] = (until, clock, stop)
                self.send_control(stop, wait_s=0.1)

    def _flush_drops(self) -> None:
        with self._lock:
            pending = {job: dict(c) for job, c in self._pending_drops.items() if any(c.values())}
            self._pending_drops.clear()
        if pending:
            self.store.add_api_drops(pending)

    # -- helpers (call with self._lock held where noted) --------------------------------------
    def _count(self, job_id: str, reason: str) -> None:
        with self._lock:
            self._pending_drops[job_id][reason] += 1

    def _set_member(self, key: str, alive: bool) -> None:
        """Lock held."""
        try:
            job_id, role, instance = keys.parse_member(key)
        except ValueError:
            log.debug("ignoring liveliness key %s", key)
            return
        roles = self._members.setdefault(job_id, {})
        if alive:
            roles.setdefault(role, set()).add(instance)
            self._members_seen[(job_id, role)].add(instance)
        else:
            roles.get(role, set()).discard(instance)


def _job_of(key: str) -> str:
    try:
        return keys.check_id(keys.job_of(key))
    except ValueError:
        return UNKNOWN_JOB
