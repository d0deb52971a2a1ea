"""The Bus over zenoh-python 1.x. The only module in zenrl that imports zenoh.

Measured pitfalls this module handles (see docs/protocol.md): puts before a remote subscriber's
declaration arrives are lost, so publishers expose ``wait_for_subscribers``; zenoh's default
congestion control drops, so every QoS here says explicitly whether to block; callbacks run on
zenoh's receive thread, so they receive plain ``bytes`` and must only enqueue.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any, cast

import zenoh

from services.common.acl import per_host_actor_rules
from services.common.settings import Settings
from shared.bus.inbox import Inbox
from shared.bus.interface import AliveCallback, BusTimeout, QueryHandler, SampleCallback
from shared.bus.qos import QoS

log = logging.getLogger(__name__)

_PRIORITY = {
    "real_time": zenoh.Priority.REAL_TIME,
    "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "interactive_low": zenoh.Priority.INTERACTIVE_LOW,
    "data_high": zenoh.Priority.DATA_HIGH,
    "data": zenoh.Priority.DATA,
    "data_low": zenoh.Priority.DATA_LOW,
}


def zenoh_config(settings: Settings) -> zenoh.Config:
    """Translate deployment settings into a zenoh config."""
    config = (
        zenoh.Config.from_file(settings.zenoh_config) if settings.zenoh_config else zenoh.Config()
    )

    def put(path: str, value: Any) -> None:
        config.insert_json5(path, json.dumps(value))

    put("mode", settings.mode)
    if settings.connect:
        put("connect/endpoints", list(settings.connect))
    if settings.listen:
        put("listen/endpoints", list(settings.listen))
    elif settings.mode != "router":
        put("listen/endpoints", [])
    put("scouting/multicast/enabled", settings.multicast_scouting)
    # A hung holder's liveliness tokens vanish after roughly one lease (measured ~1.7 s at 2 s).
    put("transport/link/tx/lease", settings.lease_ms)
    put("transport/shared_memory/enabled", settings.shm)
    if settings.tls_root_ca:
        put("transport/link/tls/root_ca_certificate", settings.tls_root_ca)
    if settings.tls_cert and settings.tls_key:
        put("transport/link/tls/listen_certificate", settings.tls_cert)
        put("transport/link/tls/listen_private_key", settings.tls_key)
        put("transport/link/tls/connect_certificate", settings.tls_cert)
        put("transport/link/tls/connect_private_key", settings.tls_key)
        put("transport/link/tls/enable_mtls", True)
    if settings.acl_actor_hosts:
        acl = json.loads(config.get_json("access_control"))
        if settings.mode != "router" or not acl.get("enabled"):
            raise ValueError(
                "ZENRL_ACL_ACTOR_HOSTS is for a router whose config has access_control enabled "
                "(deploy/zenoh/router-acl.json5)"
            )
        put("access_control", per_host_actor_rules(acl, settings.acl_actor_hosts))
    if settings.user or settings.auth_dictionary:
        usrpwd: dict[str, str] = {}
        if settings.user:
            usrpwd["user"] = settings.user
            usrpwd["password"] = settings.password
        if settings.auth_dictionary:
            usrpwd["dictionary_file"] = settings.auth_dictionary
        put("transport/auth/usrpwd", usrpwd)
    for path, value in settings.extra.items():
        put(path, value)
    return config


class _Publisher:
    def __init__(self, publisher: zenoh.Publisher) -> None:
        self._publisher = publisher

    def put(self, payload: bytes) -> None:
        self._publisher.put(payload)

    def has_subscribers(self) -> bool:
        # The status object itself is always truthy; its ``matching`` field is the answer.
        # zenoh 1.x's stub types ``matching_status`` as bool; it returns a MatchingStatus.
        status = cast(zenoh.MatchingStatus, self._publisher.matching_status)
        return bool(status.matching)

    def wait_for_subscribers(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not self.has_subscribers():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def close(self) -> None:
        try:
            self._publisher.undeclare()
        except zenoh.ZError:
            pass


class _Declared:
    """Keeps a declared zenoh entity referenced (a dropped one is undeclared) until closed."""

    def __init__(self, entity: Any) -> None:
        self._entity = entity

    def close(self) -> None:
        entity, self._entity = self._entity, None
        if entity is not None:
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass


class ZenohBus:
    """A Bus on one zenoh session."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._session = zenoh.open(zenoh_config(settings))
        self._lock = threading.Lock()
        self._closed = False

    @property
    def session(self) -> zenoh.Session:
        return self._session

    def publisher(self, key: str, qos: QoS) -> _Publisher:
        return _Publisher(
            self._session.declare_publisher(
                key,
                congestion_control=(
                    zenoh.CongestionControl.BLOCK if qos.block else zenoh.CongestionControl.DROP
                ),
                priority=_PRIORITY[qos.priority],
                express=qos.express,
                reliability=zenoh.Reliability.RELIABLE,
            )
        )

    def subscribe(self, key: str, callback: SampleCallback) -> _Declared:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # a failing callback must not kill zenoh's receive thread
                log.exception("subscriber callback on %s failed", key)

        return _Declared(self._session.declare_subscriber(key, on_sample))

    def subscribe_inbox(self, key: str, inbox: Inbox) -> _Declared:
        # Under overload the receive thread would spend its time copying payloads only to drop
        # them, starving the consumer of the GIL; checking first keeps overload cheap.
        def on_sample(sample: zenoh.Sample) -> None:
            if inbox.is_full():
                inbox.count_overflow()
            else:
                inbox.offer(str(sample.key_expr), sample.payload.to_bytes())

        return _Declared(self._session.declare_subscriber(key, on_sample))

    def serve(self, key: str, handler: QueryHandler) -> _Declared:
        def on_query(query: zenoh.Query) -> None:
            try:
                for reply_key, payload in handler(str(query.key_expr)):
                    query.reply(reply_key, payload)
            except Exception:
                log.exception("queryable %s failed", key)
                try:
                    query.reply_err(b"internal error")
                except zenoh.ZError:
                    pass
            finally:
                query.drop()

        return _Declared(self._session.declare_queryable(key, on_query))

    def query(self, key: str, timeout: float) -> list[tuple[str, bytes]]:
        # No consolidation: `jobs/active` answers every job under the same key, and zenoh's
        # default (AUTO, which is LATEST here) would keep only the last reply per key.
        replies: list[tuple[str, bytes]] = []
        for reply in self._session.get(
            key, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout
        ):
            if reply.ok is not None:
                replies.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        return replies

    def declare_alive(self, key: str) -> _Declared:
        return _Declared(self._session.liveliness().declare_token(key))

    def alive(self, key: str, timeout: float) -> list[str]:
        keys = []
        for reply in self._session.liveliness().get(key, timeout=timeout):
            if reply.ok is not None:
                keys.append(str(reply.ok.key_expr))
        return sorted(set(keys))

    def watch_alive(self, key: str, callback: AliveCallback) -> _Declared:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback on %s failed", key)

        return _Declared(
            self._session.liveliness().declare_subscriber(key, on_sample, history=True)
        )

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._session.close()
        except zenoh.ZError:
            pass


def open_bus(settings: Settings, wait_s: float = 0.0) -> ZenohBus:
    """Open the zenoh bus; in client mode, retry until a router answers or ``wait_s`` passes."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return ZenohBus(settings)
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                raise BusTimeout(
                    f"could not open zenoh ({settings.mode}, connect={list(settings.connect)}): "
                    f"{exc}"
                ) from None
            time.sleep(0.2)
