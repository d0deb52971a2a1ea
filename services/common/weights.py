"""Following a job's weights: the queryable for the latest version plus the push stream."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from services.common.jobs import DropCounter, MemberCheck
from shared.bus import keys
from shared.bus.codec import DecodeError
from shared.bus.inbox import Inbox
from shared.bus.interface import Bus, BusTimeout
from shared.bus.messages import Weights, WeightsDelta, decode_message
from shared.policies.loading import DELTA_FAMILIES

log = logging.getLogger(__name__)


class WeightsFollower:
    """Holds the newest weights seen for one job; never goes back to an older version.

    A :class:`WeightsDelta` is applied when it starts from the version held; a delta from any
    other version means one was missed, and the follower queries the full latest version.

    ``check`` turns a version into what its holder acts with (e.g. ``acting_policy``); a version
    it refuses with ``ValueError`` is dropped as ``unusable`` and the version held stays
    current, so one well-formed but unusable message never costs a job its actors. What it
    returned for the current version is ``built``.
    """

    def __init__(
        self,
        bus: Bus,
        job_id: str,
        drops: DropCounter,
        capacity: int = 8,
        check: Callable[[Weights], Any] | None = None,
    ) -> None:
        self.job_id = job_id
        self.current: Weights | None = None
        self.built: Any = None
        self._check = check
        self._is_learner = MemberCheck(bus, job_id)
        self._bus = bus
        self._drops = drops
        self._inbox = Inbox(capacity)
        self._missed_delta = False
        self._handle = bus.subscribe_inbox(keys.weights(job_id), self._inbox)

    def _consider(self, payload: bytes) -> bool:
        try:
            message = decode_message(payload, expected=(Weights, WeightsDelta))
        except DecodeError as exc:
            self._drops.add(exc.reason, channel="weights", detail=str(exc))
            return False
        if message.job_id != self.job_id:
            self._drops.add("foreign", channel="weights", detail=f"job {message.job_id!r}")
            return False
        if not self._is_learner(message.learner_id):
            # A forged version with a huge number would otherwise win over every real one.
            self._drops.add("sender", channel="weights", detail=message.learner_id)
            return False
        if self.current is not None and message.version <= self.current.version:
            return False
        if isinstance(message, WeightsDelta):
            weights = self._apply(message)
            if weights is None:
                return False
        else:
            weights = message
        return self._accept(weights)

    def set_check(self, check: Callable[[Weights], Any]) -> None:
        """Check versions from now on with ``check``, the current one too (it is dropped as
        ``unusable`` if refused, and the caller waits for a usable one with ``require``)."""
        self._check = check
        current, self.current = self.current, None
        if current is not None:
            self._accept(current)

    def _accept(self, weights: Weights) -> bool:
        built = None
        if self._check is not None:
            try:
                built = self._check(weights)
            except ValueError as exc:
                detail = f"version {weights.version}: {exc}"
                self._drops.add("unusable", channel="weights", detail=detail)
                return False
        self.current, self.built = weights, built
        return True

    def _apply(self, delta: WeightsDelta) -> Weights | None:
        current = self.current
        if current is None or current.version != delta.base_version:
            self._missed_delta = True  # the full version comes from the queryable
            return None
        applier = DELTA_FAMILIES.get(str(current.meta.get("family")))
        try:
            if applier is None:
                raise ValueError(f"family {current.meta.get('family')!r} takes no deltas")
            params = applier(current.params, delta.params, delta.meta)
        except (ValueError, KeyError, TypeError) as exc:
            self._drops.add("delta", channel="weights", detail=str(exc))
            self._missed_delta = True
            return None
        return Weights(
            job_id=delta.job_id,
            learner_id=delta.learner_id,
            seq=delta.seq,
            version=delta.version,
            params=params,
            meta=delta.meta,
        )

    def poll(self) -> bool:
        """Take any pushed weights; True if a newer version is now current."""
        newer = False
        for _, payload in self._inbox.drain():
            newer = self._consider(payload) or newer
        if self._inbox.overflow:
            # Only the newest version matters: an overflowed older version is harmless.
            self._drops.add("overflow", self._inbox.overflow, channel="weights")
            self._inbox.overflow = 0
        if self._missed_delta:
            self._missed_delta = False
            newer = self.fetch(0.5) or newer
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
