"""Bounded hand-off from bus callbacks to worker loops, and per-sender sequence tracking.

Bus callbacks run on the transport's receive thread and must never block: they copy the payload
into an :class:`Inbox` and return. When the inbox is full the sample is counted as overflow and
discarded, so a slow consumer shows up as a counter instead of stalling every publisher.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass, field


class Inbox:
    """A bounded FIFO of ``(key, payload)`` pairs, safe for one or more producer threads."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self.overflow = 0
        self._items: collections.deque[tuple[str, bytes]] = collections.deque()
        self._cond = threading.Condition()

    def offer(self, key: str, payload: bytes) -> bool:
        """Enqueue without blocking; returns False (and counts overflow) when full."""
        with self._cond:
            if len(self._items) >= self.capacity:
                self.overflow += 1
                return False
            self._items.append((key, payload))
            self._cond.notify()
            return True

    def is_full(self) -> bool:
        """A racy but cheap check, so a transport can skip copying a sample it would drop."""
        return len(self._items) >= self.capacity

    def count_overflow(self) -> None:
        with self._cond:
            self.overflow += 1

    def take(self, timeout: float) -> tuple[str, bytes] | None:
        """Wait up to ``timeout`` seconds for one item; None if none came."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def drain(self, limit: int | None = None) -> list[tuple[str, bytes]]:
        """Everything queued now (up to ``limit`` items), without waiting."""
        if not self._items:
            # Actors drain two inboxes every env step, nearly always empty: skip the lock. A put
            # racing this read is drained by the next call.
            return []
        with self._cond:
            count = len(self._items) if limit is None else min(limit, len(self._items))
            return [self._items.popleft() for _ in range(count)]

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


@dataclass
class SequenceTracker:
    """Counts gaps and duplicates in each sender's sequence numbers.

    Senders number their messages 0, 1, 2, ... per key; a sender restart comes with a fresh
    sender id (the actor's run id), so numbering restarting at 0 is not a duplicate.
    """

    gaps: int = 0  # messages missing between two received ones
    duplicates: int = 0  # a sequence number at or below one already seen
    _last: dict[str, int] = field(default_factory=dict)

    def observe(self, sender: str, seq: int) -> bool:
        """Record ``seq`` from ``sender``; False for a duplicate (which the caller should drop)."""
        last = self._last.get(sender)
        if last is None:
            self._last[sender] = seq
            return True
        if seq <= last:
            self.duplicates += 1
            return False
        self.gaps += seq - last - 1
        self._last[sender] = seq
        return True

    def skip(self, sender: str, seq: int) -> None:
        """``seq`` was used by a message dropped as invalid: count it as seen if it is the next
        one, so that the sender's next message is not a gap. Only the next one: a hostile
        payload cannot push a sender's count ahead and make its real messages look like
        duplicates (a first message needs nothing: counting starts at the first one seen)."""
        last = self._last.get(sender)
        if last is not None and seq == last + 1:
            self._last[sender] = seq

    def forget(self, sender: str) -> None:
        self._last.pop(sender, None)
