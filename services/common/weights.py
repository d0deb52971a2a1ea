"""Following a job's weights: the queryable for the latest version plus the push stream."""

from __future__ import annotations

import logging
import time

from services.common.jobs import DropCounter
from shared.bus import keys
from shared.bus.codec import DecodeError
from shared.bus.inbox import Inbox
from shared.bus.interface import Bus, BusTimeout
from shared.bus.messages import Weights, decode_message

log = logging.getLogger(__name__)


class WeightsFollower:
    """Holds the newest weights seen for one job; never goes back to an older version."""

    def __init__(self, bus: Bus, job_id: str, drops: DropCounter, capacity: int = 8) -> None:
        self.job_id = job_id
        self.current: Weights | None = None
        self._bus = bus
        self._drops = drops
        self._inbox = Inbox(capacity)
        self._handle = bus.subscribe(keys.weights(job_id), self._inbox.offer)

    def _consider(self, payload: bytes) -> bool:
        try:
            weights = decode_message(payload, expected=Weights)
        except DecodeError as exc:
            self._drops.add(exc.reason)
            log.warning("dropped weights: %s", exc)
            return False
        if weights.job_id != self.job_id:
            self._drops.add("foreign")
            return False
        if self.current is not None and weights.version <= self.current.version:
            return False
        self.current = weights
        return True

    def poll(self) -> bool:
        """Take any pushed weights; True if a newer version is now current."""
        newer = False
        for _, payload in self._inbox.drain():
            newer = self._consider(payload) or newer
        if self._inbox.overflow:
            # Only the newest version matters: an overflowed older version is harmless.
            self._drops.add("overflow", self._inbox.overflow)
            self._inbox.overflow = 0
        return newer

    def wait_newer(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a version newer than the current one."""
        item = self._inbox.take(timeout)
        if item is None:
            return False
        newer = self._consider(item[1])
        return self.poll() or newer

    def fetch(self, timeout: float) -> bool:
        """Ask the learner's queryable for the latest version; True if it was newer."""
        newer = False
        for _, payload in self._bus.query(keys.weights_latest(self.job_id), timeout):
            newer = self._consider(payload) or newer
        return newer

    def require(self, timeout: float, attempt_s: float = 1.0) -> Weights:
        """The current weights, querying until some arrive; ``BusTimeout`` after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while self.current is None:
            self.poll()
            if self.current is None:
                self.fetch(min(attempt_s, max(0.05, deadline - time.monotonic())))
            if self.current is None and time.monotonic() >= deadline:
                raise BusTimeout(f"no weights for job {self.job_id} within {timeout:.0f} s")
        return self.current

    def close(self) -> None:
        self._handle.close()
