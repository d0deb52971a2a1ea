"""The bus side of the API: records what services report, answers for active jobs, sends control.

Bus callbacks only copy samples into an :class:`Inbox`; one worker thread decodes and records
them, so a slow disk never stalls zenoh's receive thread. A message that fails to decode is
counted under its drop reason for its job and the worker goes on with the next one.
"""

from __future__ import annotations

import collections
import logging
import threading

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
    decode_message,
    encode_message,
)

log = logging.getLogger(__name__)

UNKNOWN_JOB = "_unknown"
MEMBERS_KEY = "zenrl/v1/jobs/*/members/**"
# Key segment after the job id -> the message type expected there.
_EXPECTED = {"episodes": EpisodeSummary, "status": LearnerStatus, "evaluations": Evaluation}


class Bridge:
    """Wires ``bus`` to ``store``; ``start`` declares everything, ``stop`` undeclares it."""

    def __init__(
        self,
        bus: Bus,
        store: Store,
        inbox_capacity: int = 10_000,
        control_wait_s: float = 0.5,
    ) -> None:
        self.bus, self.store = bus, store
        self.control_wait_s = control_wait_s  # how long a control put waits for a subscriber
        self._inbox = Inbox(inbox_capacity)
        self._lock = threading.Lock()
        self._progress = threading.Condition(self._lock)
        self._offered = 0  # samples queued, and samples handled, for flush()
        self._handled = 0
        self._dropped: dict[str, collections.Counter[str]] = collections.defaultdict(
            collections.Counter
        )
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
        for key in (keys.episodes("*"), keys.status("*"), keys.evaluations("*")):
            self._handles.append(self.bus.subscribe(key, self._on_sample))
        self._handles.append(self.bus.watch_alive(MEMBERS_KEY, self._on_member))
        # Tokens declared before the watcher may not be replayed by every bus: take a snapshot.
        for key in self.bus.alive(MEMBERS_KEY, timeout=0.5):
            with self._lock:
                if key not in self._watched:
                    self._set_member(key, True)
        self._handles.append(self.bus.serve(keys.jobs_active(), self._answer_active))

    def stop(self, timeout: float = 5.0) -> None:
        for handle in reversed(self._handles):
            handle.close()
        self._handles.clear()
        self._stopping.set()
        if self._worker is not None:
            self._worker.join(timeout)
            self._worker = None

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
        """Drops counted here for ``job_id``: decode failures, overflow, sequence gaps/repeats."""
        with self._lock:
            counts = dict(self._dropped.get(job_id, {}))
            tracker = self._sequences.get(job_id)
        if tracker is not None:
            counts.update({"gap": tracker.gaps, "duplicate": tracker.duplicates})
        return {reason: n for reason, n in counts.items() if n}

    def queue_depth(self) -> int:
        return len(self._inbox)

    # -- control ---------------------------------------------------------------------------
    def send_control(self, control: Control) -> bool:
        """Publish a control message; False if no subscriber matched within ``control_wait_s``.

        A service that misses a start still finds the job through the ``jobs/active`` queryable.
        """
        try:
            publisher = self.bus.publisher(keys.control(control.job_id), qos.CONTROL)
            try:
                matched = publisher.wait_for_subscribers(self.control_wait_s)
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
        return [
            (keys.jobs_active(), encode_message(JobSpec(job_id=job.id, experiment=job.spec)))
            for job in self.store.active_jobs()
        ]

    # -- the worker ------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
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
            sender = f"status/{message.learner_id}"
        else:
            sender = f"evaluations/{message.evaluator_id}"
        with self._lock:
            fresh = self._sequences[job_id].observe(sender, message.seq)
        if not fresh and isinstance(message, LearnerStatus):
            # A learner restarted under the same id numbers from 0 again: its report still counts.
            with self._lock:
                self._sequences[job_id].forget(sender)
                self._sequences[job_id].observe(sender, message.seq)
            fresh = True
        if not fresh:
            return
        if isinstance(message, EpisodeSummary):
            known = self.store.record_episode(message) or self.store.get_job(job_id) is not None
        elif isinstance(message, LearnerStatus):
            known = self.store.record_status(message)
        else:
            known = self.store.record_evaluation(message)
        if not known:
            raise DecodeError("foreign", f"job {job_id!r} is not known here")

    # -- helpers (call with self._lock held where noted) --------------------------------------
    def _count(self, job_id: str, reason: str) -> None:
        with self._lock:
            self._dropped[job_id][reason] += 1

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
        else:
            roles.get(role, set()).discard(instance)


def _job_of(key: str) -> str:
    try:
        return keys.check_id(keys.job_of(key))
    except ValueError:
        return UNKNOWN_JOB
