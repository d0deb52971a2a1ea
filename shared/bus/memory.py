"""An in-process Bus: same contract as the zenoh bus, for unit and integration tests.

Delivery is synchronous on the publisher's thread, which is the harshest case for the rule that
callbacks must not block: a test whose callback blocks deadlocks at once instead of by chance.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

from shared.bus.inbox import Inbox
from shared.bus.interface import AliveCallback, QueryHandler, SampleCallback
from shared.bus.keyexpr import intersects
from shared.bus.qos import QoS


@dataclass
class _Entry:
    key: str
    target: Callable[..., object]
    closed: bool = False


class _Handle:
    def __init__(self, bus: InMemoryBus, table: list[_Entry], entry: _Entry) -> None:
        self._bus, self._table, self._entry = bus, table, entry

    def close(self) -> None:
        self._bus._remove(self._table, self._entry)


class _TokenHandle:
    def __init__(self, bus: InMemoryBus, key: str) -> None:
        self._bus, self._key, self._closed = bus, key, False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._bus._drop_token(self._key)


class _Publisher:
    def __init__(self, bus: InMemoryBus, key: str, qos: QoS) -> None:
        self._bus, self.key, self.qos = bus, key, qos

    def put(self, payload: bytes) -> None:
        self._bus._deliver(self.key, bytes(payload))

    def has_subscribers(self) -> bool:
        return self._bus._has_subscribers(self.key)

    def wait_for_subscribers(self, timeout: float) -> bool:
        return self._bus._wait(lambda: self._bus._has_subscribers(self.key), timeout)

    def close(self) -> None:
        pass


class InMemoryBus:
    """A Bus whose messages never leave the process. Several services may share one instance."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._subscribers: list[_Entry] = []
        self._queryables: list[_Entry] = []
        self._watchers: list[_Entry] = []
        self._tokens: dict[str, int] = {}
        self.closed = False

    def publisher(self, key: str, qos: QoS) -> _Publisher:
        return _Publisher(self, key, qos)

    def subscribe(self, key: str, callback: SampleCallback) -> _Handle:
        return self._add(self._subscribers, key, callback)

    def subscribe_inbox(self, key: str, inbox: Inbox) -> _Handle:
        def offer(sample_key: str, payload: bytes) -> None:
            inbox.offer(sample_key, payload)

        return self.subscribe(key, offer)

    def serve(self, key: str, handler: QueryHandler) -> _Handle:
        return self._add(self._queryables, key, handler)

    def query(self, key: str, timeout: float) -> list[tuple[str, bytes]]:
        with self._lock:
            handlers = [e for e in self._queryables if intersects(e.key, key)]
        replies: list[tuple[str, bytes]] = []
        for entry in handlers:
            answer: list[tuple[str, bytes]] = entry.target(key)  # type: ignore[assignment]
            replies.extend(answer)
        return replies

    def declare_alive(self, key: str) -> _TokenHandle:
        with self._lock:
            self._tokens[key] = self._tokens.get(key, 0) + 1
            watchers = [e for e in self._watchers if intersects(e.key, key)]
            self._changed.notify_all()
        for entry in watchers:
            entry.target(key, True)
        return _TokenHandle(self, key)

    def alive(self, key: str, timeout: float) -> list[str]:
        with self._lock:
            return sorted(k for k in self._tokens if intersects(k, key))

    def watch_alive(self, key: str, callback: AliveCallback) -> _Handle:
        return self._add(self._watchers, key, callback)

    def close(self) -> None:
        self.closed = True

    # -- internals -------------------------------------------------------------------------
    def _add(self, table: list[_Entry], key: str, target: Callable[..., object]) -> _Handle:
        entry = _Entry(key, target)
        with self._lock:
            table.append(entry)
            self._changed.notify_all()
        return _Handle(self, table, entry)

    def _remove(self, table: list[_Entry], entry: _Entry) -> None:
        with self._lock:
            if entry in table:
                table.remove(entry)

    def _drop_token(self, key: str) -> None:
        with self._lock:
            count = self._tokens.get(key, 0) - 1
            if count > 0:
                self._tokens[key] = count
                return
            self._tokens.pop(key, None)
            watchers = [e for e in self._watchers if intersects(e.key, key)]
        for entry in watchers:
            entry.target(key, False)

    def _has_subscribers(self, key: str) -> bool:
        with self._lock:
            return any(intersects(e.key, key) for e in self._subscribers)

    def _deliver(self, key: str, payload: bytes) -> None:
        with self._lock:
            targets = [e.target for e in self._subscribers if intersects(e.key, key)]
        for target in targets:
            target(key, payload)

    def _wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        with self._changed:
            return self._changed.wait_for(predicate, timeout)
