"""How a service finds work: the API's active-jobs queryable plus control messages.

A service that starts late, or restarts, asks ``jobs/active`` at once instead of waiting for the
next start message; control messages wake it sooner than the next poll.
"""

from __future__ import annotations

import collections
import logging
import math
import re
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable

from shared.bus import keys
from shared.bus.codec import DecodeError
from shared.bus.inbox import Inbox
from shared.bus.interface import Bus, BusTimeout, Handle
from shared.bus.messages import Control, JobSpec, LearnerStatus, decode_message

log = logging.getLogger(__name__)


def fetch_active_jobs(bus: Bus, timeout: float = 1.0) -> list[JobSpec]:
    """The queued/running jobs the API knows, oldest first; empty if no API answers in time."""
    specs = []
    for _, payload in bus.query(keys.jobs_active(), timeout):
        try:
            specs.append(decode_message(payload, expected=JobSpec))
        except DecodeError as exc:
            log.warning("dropped a bad active-jobs reply: %s", exc)
    return specs


class DropCounter:
    """Messages dropped, per channel (the key they came on: ``weights``, ``control``, ...) and
    reason; shown in the job's status and in each service's ``stats``.

    Each drop may carry a detail for the log, which is rate-limited: one WARNING line per
    channel and reason every ``log_every_s`` at most, with how many were dropped since the last
    one, so a flood of bad messages costs a few log lines instead of one per message.
    """

    def __init__(self, log_every_s: float = 10.0, clock: Callable[[], float] = time.monotonic):
        self.counts: collections.Counter[tuple[str, str]] = collections.Counter()
        self._log_every_s = log_every_s
        self._clock = clock
        self._lock = threading.Lock()  # bus threads of one service may share a counter
        self._logged_at: dict[tuple[str, str], float] = {}
        self._unlogged: collections.Counter[tuple[str, str]] = collections.Counter()

    def add(self, reason: str, n: int = 1, channel: str = "", detail: str = "") -> None:
        key = (channel, reason)
        with self._lock:
            self.counts[key] += n
            self._unlogged[key] += n
            now = self._clock()
            last = self._logged_at.get(key)
            if last is not None and now - last < self._log_every_s:
                return
            self._logged_at[key] = now
            count, self._unlogged[key] = self._unlogged[key], 0
        log.warning(
            "dropped %d message(s) on %s as %s%s",
            count,
            channel or "?",
            reason,
            f", latest: {detail}" if detail else "",
        )

    def as_dict(self, channels: tuple[str, ...] | None = None) -> dict[str, int]:
        """Counts per reason, over ``channels`` (all when None)."""
        totals: collections.Counter[str] = collections.Counter()
        with self._lock:
            for (channel, reason), n in self.counts.items():
                if channels is None or channel in channels:
                    totals[reason] += n
        return dict(totals)

    def by_channel(self) -> dict[str, dict[str, int]]:
        """Counts per channel, then reason (a service's ``stats`` message carries this)."""
        out: dict[str, dict[str, int]] = {}
        with self._lock:
            for (channel, reason), n in self.counts.items():
                out.setdefault(channel or "other", {})[reason] = n
        return out


class MemberCheck:
    """Does an instance id hold the job's token of ``role`` (a learner, by default)?

    ``status`` and ``weights`` decide a job's state and policy, and ``evaluation`` its stop and
    its final table, so receivers take them only from the job's learner (evaluator). Ids found
    holding the token are kept; an id found without one is asked again only after
    ``recheck_s``, and at most ``checks_per_s`` unknown ids are asked about per second, so a
    flood of forged ids costs a few liveliness queries, not one each.
    """

    def __init__(
        self,
        bus: Bus,
        job_id: str,
        role: str = "learner",
        recheck_s: float = 2.0,
        checks_per_s: int = 5,
    ) -> None:
        self._bus, self._job_id, self._role = bus, job_id, role
        self._recheck_s, self._checks_per_s = recheck_s, checks_per_s
        self._members: set[str] = set()
        self._refused: dict[str, float] = {}  # id -> when it was found without a token
        self._window = (-math.inf, 0)  # (start of this second, queries in it)

    def __call__(self, instance_id: str) -> bool:
        if instance_id in self._members:
            return True
        now = time.monotonic()
        if now - self._refused.get(instance_id, -math.inf) < self._recheck_s:
            return False
        start, used = self._window
        if now - start >= 1.0:
            start, used = now, 0
        if used >= self._checks_per_s:
            return False
        self._window = (start, used + 1)
        try:
            key = keys.job_member(self._job_id, self._role, instance_id)
        except ValueError:
            return False
        if self._bus.alive(key, 0.5):
            self._members.add(instance_id)
            self._refused.pop(instance_id, None)
            return True
        if len(self._refused) > 1000:  # bounded: forget the oldest refusals
            self._refused.pop(next(iter(self._refused)))
        self._refused[instance_id] = now
        return False


class JobEvents:
    """Control messages and the learner's status for one job, read without blocking the bus."""

    def __init__(self, bus: Bus, job_id: str, drops: DropCounter) -> None:
        self.job_id = job_id
        self.stop_requested = threading.Event()
        self.learner_state = ""
        self.last_status: LearnerStatus | None = None
        self._is_learner = MemberCheck(bus, job_id)
        self._drops = drops
        self._inbox = Inbox(256)
        self._handles: list[Handle] = [
            bus.subscribe_inbox(keys.control(job_id), self._inbox),
            bus.subscribe_inbox(keys.status(job_id), self._inbox),
        ]

    def poll(self) -> None:
        """Apply every queued control/status message."""
        for key, payload in self._inbox.drain():
            channel = "status" if key.endswith("/status") else "control"
            try:
                message = decode_message(payload, expected=(Control, LearnerStatus))
            except DecodeError as exc:
                self._drops.add(exc.reason, channel=channel, detail=str(exc))
                continue
            if message.job_id != self.job_id:
                self._drops.add("foreign", channel=channel)
            elif isinstance(message, Control) and message.command == "stop":
                self.stop_requested.set()
            elif isinstance(message, LearnerStatus):
                if not self._is_learner(message.learner_id):
                    # A status ends a job for its actors: only the job's learner may send one.
                    self._drops.add("sender", channel=channel, detail=message.learner_id)
                    continue
                self.learner_state = message.state
                self.last_status = message
        if self._inbox.overflow:
            self._drops.add("overflow", self._inbox.overflow, channel="control")
            self._inbox.overflow = 0

    @property
    def finished(self) -> bool:
        return self.stop_requested.is_set() or self.learner_state in ("done", "failed", "stopped")

    def close(self) -> None:
        for handle in self._handles:
            handle.close()


class JobWaker:
    """Wakes a waiting service when a start control message arrives (any job)."""

    def __init__(self, bus: Bus) -> None:
        self.event = threading.Event()
        self._handle = bus.subscribe(keys.control("*"), lambda key, payload: self.event.set())

    def wait(self, timeout: float) -> None:
        self.event.wait(timeout)
        self.event.clear()

    def close(self) -> None:
        self._handle.close()


def stop_on_signals(stop: threading.Event) -> None:
    """SIGTERM and SIGINT set ``stop`` so that loops finish their step and close cleanly."""

    def handler(signum: int, frame: object) -> None:
        stop.set()

    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, handler)


def serve_jobs(
    bus: Bus,
    role: str,
    instance_id: str,
    stop: threading.Event,
    run_job: Callable[[JobSpec], bool | None],
    max_jobs: int | None = None,
    idle_poll_s: float = 1.0,
    accept: Callable[[JobSpec], bool] = lambda spec: True,
    choose: Callable[[list[JobSpec]], JobSpec | None] | None = None,
) -> None:
    """The loop every worker service runs: hold a liveliness token, take the oldest active job
    it has not done (and ``accept``s), run it, repeat until ``stop`` (or ``max_jobs`` jobs).

    ``choose`` replaces "the oldest": it gets the candidates oldest first and returns the one to
    run, or None to wait (the actor pool, ``services/sim_actor/pool.py``). A ``run_job`` that
    returns True left the job before its end and may take it again; it is not counted as done.
    A job that fails is logged and counted as done here; one failing job never stops the service.
    """
    token = bus.declare_alive(keys.alive(role, instance_id))
    waker = JobWaker(bus)
    finished: set[str] = set()
    try:
        while not stop.is_set() and (max_jobs is None or len(finished) < max_jobs):
            candidates = (s for s in fetch_active_jobs(bus) if s.job_id not in finished)
            if choose is None:
                spec = next((s for s in candidates if accept(s)), None)
            else:
                spec = choose([s for s in candidates if accept(s)])
            if spec is None:
                waker.wait(idle_poll_s)
                continue
            left_early = False
            try:
                left_early = run_job(spec) is True
            except BusTimeout as exc:
                log.warning("%s %s left job %s: %s", role, instance_id, spec.job_id, exc)
            except Exception:
                log.exception("%s %s failed on job %s", role, instance_id, spec.job_id)
            if not left_early:
                finished.add(spec.job_id)
    finally:
        waker.close()
        token.close()


def new_instance_id(role: str, host: str = "") -> str:
    """A fresh id for a service instance that names its machine, e.g. ``actor-gpu3-1a2b3c4d``.

    ``host`` defaults to this machine's host name; under compose, where that is a random container
    id, ``ZENRL_HOST_LABEL`` passes the machine's name in. Characters a key segment cannot hold
    become ``-``, and the label is cut so that the id fits a segment's 64 characters.
    """
    label = re.sub(r"[^A-Za-z0-9_.-]+", "-", host or socket.gethostname())[:40].strip("-.")
    suffix = uuid.uuid4().hex[:8]
    return f"{role}-{label}-{suffix}" if label else f"{role}-{suffix}"
