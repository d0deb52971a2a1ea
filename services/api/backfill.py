"""What the API missed while it was down or cut off, taken from the services' logs.

Actors keep the episode summaries they sent (``keys.episode_log``) and evaluators their final
evaluations (``keys.evaluation_log``). The API asks for them once at start, for every live job
(it may have restarted), and again for each job whose episode stream shows a gap (the router or
a link was down). Repeats are ignored by the store's keys.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from services.api.members import Members
from services.api.store import Store
from shared.bus import keys
from shared.bus.codec import DecodeError
from shared.bus.interface import Bus
from shared.bus.messages import EpisodeSummary, Evaluation, decode_message

log = logging.getLogger(__name__)

BACKFILL_EVERY_S = 2.0  # a burst of gaps (a router restart) costs one query per job


class Backfill:
    """Backfills ``store`` from the logs on ``bus``; a reply that fails a check is counted with
    ``count(job_id, reason)``. ``run`` is the backfill thread, until ``stopping`` is set."""

    def __init__(
        self,
        bus: Bus,
        store: Store,
        members: Members,
        count: Callable[[str, str], None],
        stopping: threading.Event,
        every_s: float = BACKFILL_EVERY_S,
    ) -> None:
        self.bus, self.store, self.members = bus, store, members
        self.every_s = every_s
        self._count = count
        self._stopping = stopping
        self._lock = threading.Lock()
        self._gap_jobs: set[str] = set()  # jobs with a gap in an episode stream: backfill them
        self._gap_seen = threading.Event()

    def note_gap(self, job_id: str) -> None:
        """The job's episode stream has a gap: the missing summaries are in the actor's log."""
        with self._lock:
            self._gap_jobs.add(job_id)
            self._gap_seen.set()

    def run(self) -> None:
        """Backfill every live job once, then each job whose episode stream shows a gap, at
        most every ``every_s``."""
        job_ids: list[str] | None = None  # None: every active job
        while not self._stopping.is_set():
            try:
                self.episodes(job_ids=job_ids)
            except Exception:  # e.g. the store closed under it at shutdown: nothing to lose
                if not self._stopping.is_set():
                    log.exception("backfilling the curves failed")
            while not self._gap_seen.wait(1.0):
                if self._stopping.is_set():
                    return
            self._stopping.wait(self.every_s)  # one query for a burst of gaps
            with self._lock:
                job_ids, self._gap_jobs = sorted(self._gap_jobs), set()
                self._gap_seen.clear()

    def episodes(self, timeout: float = 5.0, job_ids: list[str] | None = None) -> int:
        """Ask every actor for the episodes it sent on the live jobs (or on ``job_ids``) and
        record those missing; the replies bypass the sequence tracker, as old numbers would look
        like duplicates. A job with no ``job_ids``, or whose learner is done, has its final
        evaluation looked for too. Returns how many episodes were added."""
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
                    self.members.require_running("actor", message.actor_id)
                except DecodeError as exc:
                    self._count(job.id, exc.reason)
                    continue
                added += int(self.store.record_episode(message))
            if job_ids is None or job.learner_state == "done":
                self.final(job.id, timeout)
        if added:
            log.info("backfilled %d episodes sent while the API was down", added)
        return added

    def final(self, job_id: str, timeout: float = 2.0) -> bool:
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
                self.members.require_running("evaluator", message.evaluator_id)
            except DecodeError as exc:
                self._count(job_id, exc.reason)
                continue
            if message.phase == "final" and self.store.record_evaluation(message):
                evaluator = message.evaluator_id
                log.info("job %s: took its final evaluation from %s's log", job_id, evaluator)
                return True
        return False
