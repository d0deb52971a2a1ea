"""Weights broadcast: from the learner's put of a 1 MiB Weights message to every actor holding it.

Processes (all ``spawn``): a zenoh router on a free loopback port, one learner-side publisher and
N actors, all zenoh clients as in the real stack. The publisher puts an encoded
:class:`~shared.bus.messages.Weights` message (``pi/w0`` and ``vf/w0``, float32, 1 MiB of arrays
in all) with :data:`shared.bus.qos.WEIGHTS`. Each actor follows the job with the actors' real
:class:`services.common.weights.WeightsFollower` (zenoh callback -> Inbox -> ``decode_message``,
which verifies the sha256 over the arrays) and, once the new version is current, replies with a
small ack carrying its clock reading. The next version is published only after every ack (or a
timeout) plus a short gap, so no publish queues behind the previous one.

Clocks: ``time.monotonic_ns()`` is ``CLOCK_MONOTONIC``, one clock for every process on a Linux
host, so the actor's "verified" reading minus the publisher's "before put" reading is a one-way
latency. (``perf_counter`` is not documented as comparable across processes, so it is not used
for that.) The ack round trip (put -> last ack received) is reported too, as a cross-check that
needs no shared clock; it includes the ack's own trip back.
"""

from __future__ import annotations

import queue
import time
from multiprocessing.context import SpawnProcess
from multiprocessing.synchronize import Event
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np

from bench._common import (
    LOOPBACK,
    SPAWN,
    Placement,
    client_settings,
    percentile,
    process,
    reap,
    start_router,
    wait_events,
)

if TYPE_CHECKING:
    from shared.bus.interface import Publisher

JOB_ID = "bench-weights"
ARRAY_SHAPE = (512, 256)  # float32: two of these are 1 MiB
META = {"family": "mlp", "bench": True}


def ack_key(actor_id: str = "*") -> str:
    return f"zenrl/v1/bench/{JOB_ID}/acks/{actor_id}"


def make_params(version: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    params = {
        "pi/w0": rng.standard_normal(ARRAY_SHAPE).astype(np.float32),
        "vf/w0": rng.standard_normal(ARRAY_SHAPE).astype(np.float32),
    }
    params["pi/w0"][0, 0] = float(version)  # every version's checksum differs
    return params


def raw_key() -> str:
    return f"zenrl/v1/bench/{JOB_ID}/raw"


def ack_publisher(bus: Any, actor_id: str) -> Publisher:
    """The actor's ack publisher, once the publisher's ack subscriber has matched it."""
    from shared.bus import qos

    acks = bus.publisher(ack_key(actor_id), qos.CONTROL)
    if not acks.wait_for_subscribers(30.0):
        raise TimeoutError("the publisher's ack subscriber never matched")
    return acks


def raw_actor(bus: Any, actor_id: str, ready: Event, stop: Event, results: Any) -> None:
    """Raw zenoh, the reference: take the same bytes on a plain subscriber (no decode, no
    checksum) and ack each with the version its first 8 bytes carry."""
    inbox: queue.SimpleQueue[tuple[int, bytes]] = queue.SimpleQueue()
    handle = bus.subscribe(raw_key(), lambda key, p: inbox.put((time.monotonic_ns(), p[:8])))
    acks = ack_publisher(bus, actor_id)
    ready.set()
    received = 0
    while not stop.is_set():
        try:
            got_ns, head = inbox.get(timeout=0.1)
        except queue.Empty:
            continue
        version = int.from_bytes(head, "little")
        acks.put(msgpack.packb({"actor": actor_id, "version": version, "t": got_ns}))
        received += 1
    results.put({"role": "actor", "actor": actor_id, "received": received, "drops": {}})
    handle.close()
    acks.close()


def actor_main(
    index: int, router: str, shm: bool, ready: Event, stop: Event, results: Any, raw: bool = False
) -> None:
    """Follow the job's weights; ack each new version with the time it was verified (``raw``:
    :func:`raw_actor`)."""
    from services.common.jobs import DropCounter
    from services.common.weights import WeightsFollower
    from services.common.zenoh_bus import ZenohBus

    actor_id = f"actor-{index}"
    bus = ZenohBus(client_settings(router, shm))
    drops = DropCounter()
    try:
        if raw:
            raw_actor(bus, actor_id, ready, stop, results)
            return
        follower = WeightsFollower(bus, JOB_ID, drops)
        acks = ack_publisher(bus, actor_id)
        ready.set()
        received = 0
        while not stop.is_set():
            if follower.wait_newer(0.1):
                verified_ns = time.monotonic_ns()
                assert follower.current is not None
                ack = {"actor": actor_id, "version": follower.current.version, "t": verified_ns}
                acks.put(msgpack.packb(ack))
                received += 1
        results.put(
            {"role": "actor", "actor": actor_id, "received": received, "drops": drops.as_dict()}
        )
        follower.close()
        acks.close()
    finally:
        bus.close()


class _Broadcast:
    """The learner side of one publish: put a version, then wait for every actor's ack of it."""

    def __init__(
        self,
        pub: Publisher,
        inbox: queue.SimpleQueue[tuple[int, bytes]],
        actors: int,
        ack_timeout_s: float,
        raw: bool = False,
    ) -> None:
        self.pub, self.inbox = pub, inbox
        self.actors, self.ack_timeout_s = actors, ack_timeout_s
        self.raw = raw  # the same bytes behind an 8-byte version, on a plain key
        self.payload_bytes = 0

    def publish(self, version: int) -> dict[str, Any]:
        """Put ``version`` and wait (up to ``ack_timeout_s``) for the acks; its record."""
        from shared.bus.messages import Weights, encode_message

        weights = Weights(JOB_ID, "bench-learner", version, version, make_params(version), META)
        encode_start = time.perf_counter()
        payload = encode_message(weights)  # includes the sha256 over the arrays
        if self.raw:
            payload = version.to_bytes(8, "little") + payload
        encode_s = time.perf_counter() - encode_start
        self.payload_bytes = len(payload)
        put_ns = time.monotonic_ns()
        self.pub.put(payload)
        verified, acked = self._acks(version)
        return {
            "version": version,
            "encode_ms": encode_s * 1e3,
            "one_way_ms": {a: (t - put_ns) / 1e6 for a, t in verified.items()},
            "round_trip_ms": (max(acked.values()) - put_ns) / 1e6 if acked else None,
            "complete": len(acked) == self.actors,
        }

    def _acks(self, version: int) -> tuple[dict[str, int], dict[str, int]]:
        """Each actor's ack of ``version``: when it verified it (its clock), and when its ack
        came back (this one's)."""
        verified: dict[str, int] = {}
        acked: dict[str, int] = {}
        deadline = time.monotonic() + self.ack_timeout_s
        while len(acked) < self.actors and time.monotonic() < deadline:
            try:
                recv_ns, raw = self.inbox.get(timeout=max(0.001, deadline - time.monotonic()))
            except queue.Empty:
                break
            ack = msgpack.unpackb(raw)
            if ack["version"] == version:
                verified[ack["actor"]] = ack["t"]
                acked[ack["actor"]] = recv_ns
        return verified, acked

    def warm_up(self, warmup: int, gap_s: float) -> int:
        """Publish until ``warmup`` versions are out and the last one reached every actor (their
        subscriptions reach the router at their own pace); how many were published."""
        deadline = time.monotonic() + 30.0
        published = 0
        complete = False
        while published < warmup or not complete:
            published += 1
            complete = self.publish(published)["complete"]
            time.sleep(gap_s)
            if time.monotonic() > deadline:
                raise TimeoutError("actors never all acked during the warm-up")
        return published


def _decode_verify_ms(repeats: int = 10) -> list[float]:
    """What an actor spends on decode + sha256 check, measured off the publishes' clock."""
    from shared.bus.messages import Weights, decode_message, encode_message

    payload = encode_message(Weights(JOB_ID, "bench-learner", 0, 0, make_params(0), META))
    decode_ms = []
    for _ in range(repeats):
        started = time.perf_counter()
        decode_message(payload, expected=Weights)
        decode_ms.append((time.perf_counter() - started) * 1e3)
    return decode_ms


def publisher_main(
    router: str,
    shm: bool,
    actors: int,
    publishes: int,
    warmup: int,
    gap_s: float,
    ack_timeout_s: float,
    ready: Event,
    go: Event,
    results: Any,
    raw: bool = False,
) -> None:
    """Publish ``warmup + publishes`` versions, one at a time; report per-publish latencies."""
    from services.common.zenoh_bus import ZenohBus
    from shared.bus import keys, qos

    bus = ZenohBus(client_settings(router, shm))
    inbox: queue.SimpleQueue[tuple[int, bytes]] = queue.SimpleQueue()
    try:
        ack_handle = bus.subscribe(ack_key(), lambda key, p: inbox.put((time.monotonic_ns(), p)))
        # Followers take weights only from a learner holding the job's token, as a real one does.
        member = bus.declare_alive(keys.job_member(JOB_ID, "learner", "bench-learner"))
        pub = bus.publisher(raw_key() if raw else keys.weights(JOB_ID), qos.WEIGHTS)
        ready.set()
        go.wait()
        if not pub.wait_for_subscribers(30.0):
            raise TimeoutError("no actor subscribed to the weights")
        broadcast = _Broadcast(pub, inbox, actors, ack_timeout_s, raw)
        warm_done = broadcast.warm_up(warmup, gap_s)
        measured = []
        for version in range(warm_done + 1, warm_done + publishes + 1):
            measured.append(broadcast.publish(version))
            time.sleep(gap_s)
        report = {
            "role": "publisher",
            "records": measured,
            "warmup": warm_done,
            "payload_bytes": broadcast.payload_bytes,
            "decode_verify_ms_p50": percentile(_decode_verify_ms(), 50),
        }
        results.put(report)
        pub.close()
        member.close()
        ack_handle.close()
    finally:
        bus.close()


def run(
    actors: int = 2,
    publishes: int = 50,
    warmup: int = 5,
    gap_s: float = 0.02,
    ack_timeout_s: float = 5.0,
    shm: bool = True,
    timeout_s: float = 120.0,
    placement: Placement = LOOPBACK,
    raw: bool = False,
) -> dict[str, Any]:
    """The measurement; the publisher runs beside the router, actor ``i`` on
    ``placement.actor(i)``; ``raw``: the same bytes over plain zenoh, acked on arrival."""
    endpoint, router, router_stop = start_router(shm, placement=placement)
    results = SPAWN.Queue()
    go, stop = SPAWN.Event(), SPAWN.Event()
    actor_ready = [SPAWN.Event() for _ in range(actors)]
    pub_ready = SPAWN.Event()
    publisher = process(
        publisher_main,
        (
            endpoint,
            shm,
            actors,
            publishes,
            warmup,
            gap_s,
            ack_timeout_s,
            pub_ready,
            go,
            results,
            raw,
        ),  # fmt: skip
        "bench-weights-publisher",
        placement.head_ns,
    )
    actor_procs = [
        process(
            actor_main,
            (i, endpoint, shm, actor_ready[i], stop, results, raw),
            f"bench-weights-actor-{i}",
            placement.actor(i),
        )
        for i in range(actors)
    ]
    processes = [publisher, *actor_procs]
    try:
        publisher.start()  # its ack subscriber exists before any actor waits for it
        wait_events([pub_ready], timeout_s, processes)
        for actor in actor_procs:
            actor.start()
        wait_events(actor_ready, timeout_s, processes)
        go.set()
        deadline = time.monotonic() + timeout_s + publishes * (ack_timeout_s + gap_s)
        collected = _collect(results, publisher, actors, stop, deadline)
    finally:
        stop.set()
        go.set()
        reap(processes)
        router_stop.set()
        reap([router])
    return _summary(collected, actors, publishes, shm, gap_s)


def _collect(
    results: Any, publisher: SpawnProcess, actors: int, stop: Event, deadline: float
) -> list[dict[str, Any]]:
    """The publisher's report, then (once ``stop`` tells the actors) every actor's."""
    collected: list[dict[str, Any]] = []
    while not any(c["role"] == "publisher" for c in collected):
        try:
            collected.append(results.get(timeout=0.2))
        except queue.Empty:
            if time.monotonic() > deadline:
                raise TimeoutError("weights benchmark did not finish in time") from None
            if publisher.exitcode not in (None, 0):
                raise RuntimeError(f"publisher exited with {publisher.exitcode}") from None
    stop.set()
    while sum(1 for c in collected if c["role"] == "actor") < actors:
        try:
            collected.append(results.get(timeout=max(0.1, deadline - time.monotonic())))
        except queue.Empty:
            raise TimeoutError("actors did not report") from None
    return collected


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": float("nan"), "p95": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "p50": percentile(values, 50),
        "p95": percentile(values, 95),
        "p99": percentile(values, 99),
        "max": max(values),
    }


def _summary(
    collected: list[dict[str, Any]], actors: int, publishes: int, shm: bool, gap_s: float
) -> dict[str, Any]:
    """The benchmark's result from the processes' reports."""
    published = next(c for c in collected if c["role"] == "publisher")
    records = published["records"]
    all_actors = [max(r["one_way_ms"].values()) for r in records if r["complete"]]
    round_trips = [r["round_trip_ms"] for r in records if r["complete"]]
    per_actor: dict[str, list[float]] = {}
    for record in records:
        for actor, ms in record["one_way_ms"].items():
            per_actor.setdefault(actor, []).append(ms)
    return {
        "description": (
            f"1 publisher -> {actors} actor processes via a zenoh router (clients, tcp "
            "loopback), Weights with 1 MiB of float32 arrays, WEIGHTS QoS; actors use "
            "WeightsFollower (Inbox -> decode_message with sha256 check); one publish at a time"
        ),
        "clock": (
            "one_way: actor's time.monotonic_ns() after the new version is decoded and "
            "checksum-verified minus the publisher's time.monotonic_ns() just before put "
            "(CLOCK_MONOTONIC is system-wide on Linux, so readings from different processes on "
            "one host compare); all_actors = the slowest actor per publish. round_trip: put -> "
            "last ack received, on the publisher's clock alone (includes the ack's trip back)"
        ),
        "actors": actors,
        "publishes": publishes,
        "complete_publishes": len(all_actors),
        "warmup_publishes": published["warmup"],
        "payload_bytes": published["payload_bytes"],
        "shm": shm,
        "gap_s": gap_s,
        "all_actors_ms": _stats(all_actors),
        "round_trip_ms": _stats(round_trips),
        "per_actor_p50_ms": {a: percentile(v, 50) for a, v in sorted(per_actor.items())},
        "encode_ms_p50": percentile([r["encode_ms"] for r in records], 50),
        "decode_verify_ms_p50": published["decode_verify_ms_p50"],
        "actor_reports": [c for c in collected if c["role"] == "actor"],
    }
