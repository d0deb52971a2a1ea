"""The Bus interface every service is written against.

Two implementations: :class:`shared.bus.memory.InMemoryBus` (one process, for tests) and
``services.common.zenoh_bus.ZenohBus`` (real runs). Payloads are bytes made by
:func:`shared.bus.messages.encode_message`; the bus neither knows nor cares what is inside.

Callbacks handed to ``subscribe`` and ``watch_alive`` may run on a transport thread: they must
return quickly and never block (hand the payload to an :class:`shared.bus.inbox.Inbox`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from shared.bus.inbox import Inbox
from shared.bus.qos import QoS

SampleCallback = Callable[[str, bytes], None]
QueryHandler = Callable[[str], list[tuple[str, bytes]]]
AliveCallback = Callable[[str, bool], None]


class BusTimeout(TimeoutError):
    """A blocking bus call ran past its timeout."""


class Handle(Protocol):
    """Something declared on the bus that lives until ``close`` (subscriber, token, queryable)."""

    def close(self) -> None: ...


class Publisher(Protocol):
    def put(self, payload: bytes) -> None: ...

    def has_subscribers(self) -> bool: ...

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Block until at least one subscriber matches, or ``timeout`` seconds pass."""
        ...

    def close(self) -> None: ...


class Bus(Protocol):
    def publisher(self, key: str, qos: QoS) -> Publisher: ...

    def subscribe(self, key: str, callback: SampleCallback) -> Handle: ...

    def subscribe_inbox(self, key: str, inbox: Inbox) -> Handle:
        """Copy samples on ``key`` into ``inbox``; when it is full, count overflow, copy nothing."""
        ...

    def serve(self, key: str, handler: QueryHandler) -> Handle:
        """Answer queries on ``key``: ``handler(selector_key)`` returns ``[(key, payload)]``."""
        ...

    def query(self, key: str, timeout: float) -> list[tuple[str, bytes]]:
        """All replies to a query on ``key`` that arrive within ``timeout`` seconds."""
        ...

    def declare_alive(self, key: str) -> Handle:
        """Hold a liveliness token on ``key`` until the handle is closed or the process dies."""
        ...

    def alive(self, key: str, timeout: float) -> list[str]:
        """Keys of the liveliness tokens currently held that match ``key``."""
        ...

    def watch_alive(self, key: str, callback: AliveCallback) -> Handle:
        """``callback(token_key, alive)`` on every token matching ``key`` appearing or leaving."""
        ...

    def close(self) -> None: ...
