"""Bus ingest: transitions per second one learner-side receiver accepts from two actor processes.

Two paths are measured with the same publishers and the same bytes, in separate runs:

- ``learner``: the learner's real path. The receiver subscribes exactly as
  :class:`services.learner.service.JobLearner` does (``ZenohBus.subscribe`` -> its zenoh callback
  copies the payload into the learner's :class:`~shared.bus.inbox.Inbox`), and its main loop
  takes and drains the inbox as ``JobLearner._train`` does, calling ``JobLearner.ingest``
  (``decode_message`` with full validation, job check, ``SequenceTracker``, on-policy version
  check) on a real ``JobLearner`` whose algorithm is replaced by one that only counts rows.
- ``raw``: a plain zenoh subscriber on the same session type whose callback only counts bytes.

Each run is its own set of processes: a zenoh router on a free loopback port, the receiver and
two publishers as zenoh clients (as in the real stack), all started with ``spawn``. Publishers
encode a fresh :class:`~shared.bus.messages.TransitionBatch` per message (increasing ``seq``)
and put it with :data:`shared.bus.qos.EXPERIENCE` (BLOCK). The receiver counts what it accepts
in a fixed window after a warm-up.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import queue
import shutil
import tempfile
import time
from collections.abc import Iterator
from multiprocessing.synchronize import Event
from pathlib import Path
from typing import Any

from bench._common import (
    LOOPBACK,
    SPAWN,
    Placement,
    client_settings,
    core_split,
    median,
    pin_to,
    process,
    reap,
    start_router,
    wait_events,
)
from bench.ingest_job import (
    JOB_ID,
    OBS_DIM,
    CountingAlgorithm,
    encoded_batch,
    ingest_cpu_cost,
    make_batch_arrays,
    make_job_learner,
)
from shared.bus import keys

MODES = ("learner", "raw")


# -- processes --------------------------------------------------------------------------------


def publisher_main(
    index: int,
    router: str,
    shm: bool,
    rows: int,
    max_messages: int,
    ready: Event,
    go: Event,
    stop: Event,
    results: Any,
    cores: frozenset[int] | None = None,
) -> None:
    """One actor: publish encoded batches with EXPERIENCE QoS until ``stop`` (or the cap)."""
    from services.common.zenoh_bus import ZenohBus
    from shared.bus import qos

    pin_to(cores)
    bus = ZenohBus(client_settings(router, shm))
    actor_id = f"actor-{index}"
    run_id = f"run{index}-{time.time_ns() % 10**9}"
    try:
        pub = bus.publisher(keys.transitions(JOB_ID, actor_id), qos.EXPERIENCE)
        if not pub.wait_for_subscribers(30.0):
            raise TimeoutError("no receiver subscribed")
        arrays = make_batch_arrays(rows, seed=index)
        payload_bytes = len(encoded_batch(actor_id, run_id, 0, arrays))
        ready.set()
        go.wait()
        seq = 0
        started = time.perf_counter()
        while seq < max_messages and not stop.is_set():
            for _ in range(8):  # check the stop event every few messages only
                pub.put(encoded_batch(actor_id, run_id, seq, arrays))
                seq += 1
                if seq >= max_messages:
                    break
        elapsed = time.perf_counter() - started
        results.put(
            {
                "role": "publisher",
                "index": index,
                "messages": seq,
                "seconds": elapsed,
                "payload_bytes": payload_bytes,
            }
        )
        stop.wait(30.0)  # stay connected until the receiver has counted
        pub.close()
    finally:
        bus.close()


def receiver_main(
    mode: str,
    router: str,
    shm: bool,
    rows: int,
    expected_messages: int,
    warmup_s: float,
    window_s: float,
    ready: Event,
    go: Event,
    results: Any,
    cores: frozenset[int] | None = None,
) -> None:
    """The learner side: count what is accepted in ``[warmup, warmup + window]`` after ``go``.

    The window also ends once ``expected_messages`` are accounted for (accepted, overflowed or
    dropped), which is how a capped run (the smoke test) finishes early.
    """
    with receiver_session(router, shm, cores) as (bus, checkpoint_root):
        if mode == "learner":
            result = _receive_learner(
                bus, checkpoint_root, expected_messages, warmup_s, window_s, ready, go
            )
        elif mode == "raw":
            counts = {"bytes": 0, "messages": 0}

            def on_sample(sample: Any) -> None:
                counts["bytes"] += len(sample.payload)
                counts["messages"] += 1

            subscriber = bus.session.declare_subscriber(keys.transitions(JOB_ID), on_sample)
            result = measure_window(
                lambda: (counts["messages"] * rows, counts["messages"], counts["bytes"]),
                lambda: counts["messages"],
                expected_messages,
                warmup_s,
                window_s,
                ready,
                go,
            )
            subscriber.undeclare()
        else:
            raise ValueError(f"unknown mode {mode!r}")
        result.update(role="receiver", mode=mode)
        results.put(result)


@contextlib.contextmanager
def receiver_session(
    router: str, shm: bool, cores: frozenset[int] | None
) -> Iterator[tuple[Any, Path]]:
    """A receiver process's setting: pinned to ``cores``, a zenoh client of ``router``, and a
    scratch checkpoint folder for a ``JobLearner``; both closed and removed on the way out."""
    from services.common.zenoh_bus import ZenohBus

    pin_to(cores)
    bus = ZenohBus(client_settings(router, shm))
    checkpoint_root = Path(tempfile.mkdtemp(prefix="zenrl-bench-ingest-"))
    try:
        yield bus, checkpoint_root
    finally:
        bus.close()
        shutil.rmtree(checkpoint_root, ignore_errors=True)


def measure_window(
    snapshot: Any,
    accounted: Any,
    expected_messages: int,
    warmup_s: float,
    window_s: float,
    ready: Event,
    go: Event,
    step: Any = None,
) -> dict[str, Any]:
    """Snapshot ``(rows, messages, bytes)`` at the window's edges; ``step`` runs the loop body."""
    ready.set()
    go.wait()
    start = time.perf_counter()
    t0, c0 = None, (0, 0, 0)
    while True:
        now = time.perf_counter()
        if t0 is None and now - start >= warmup_s:
            t0, c0 = now, snapshot()
        if step is not None:
            step()
        else:
            time.sleep(0.005)
        now = time.perf_counter()
        done = accounted() >= expected_messages
        if t0 is not None and (now - t0 >= window_s or done):
            t1, c1 = now, snapshot()
            break
        if done and t0 is None:  # everything arrived during the warm-up: measure from start
            t0, c0 = start, (0, 0, 0)
    seconds = max(t1 - t0, 1e-9)
    return {
        "rows": c1[0] - c0[0],
        "messages": c1[1] - c0[1],
        "bytes": c1[2] - c0[2],
        "seconds": seconds,
        "rows_per_s": (c1[0] - c0[0]) / seconds,
        "messages_per_s": (c1[1] - c0[1]) / seconds,
    }


def _receive_learner(
    bus: Any,
    checkpoint_root: Path,
    expected_messages: int,
    warmup_s: float,
    window_s: float,
    ready: Event,
    go: Event,
) -> dict[str, Any]:

    learner = make_job_learner(bus, checkpoint_root)
    algorithm: CountingAlgorithm = learner.algorithm
    # The subscription JobLearner.run declares: ZenohBus.subscribe_inbox into its data inbox.
    handle = bus.subscribe_inbox(keys.transitions(JOB_ID), learner.data)

    def seen() -> int:  # messages the callback saw: accepted, refused, dropped or still queued
        drops = sum(learner.drops.as_dict().values())
        return algorithm.batches + learner.data.overflow + len(learner.data) + drops

    def step() -> None:  # one pass of JobLearner._train's ingest part
        learner.ingest_pending(0.05)

    def accounted() -> int:
        drops = sum(learner.drops.as_dict().values())
        return algorithm.batches + learner.data.overflow + drops + learner.sequences.duplicates

    offered: list[tuple[float, int]] = []  # (time, messages the callback saw) per snapshot

    def snapshot() -> tuple[int, int, int]:
        offered.append((time.perf_counter(), seen()))
        return algorithm.rows, algorithm.batches, 0  # bytes: the raw path reports them

    result = measure_window(
        snapshot,
        accounted,
        expected_messages,
        warmup_s,
        window_s,
        ready,
        go,
        step,
    )
    handle.close()
    (t0, m0), (t1, m1) = offered[0], offered[-1]
    offered_per_s = (m1 - m0) / (t1 - t0) if len(offered) > 1 and t1 > t0 else float("nan")
    result.update(
        offered_messages_per_s=offered_per_s,
        inbox_overflow=learner.data.overflow,
        inbox_capacity=learner.data.capacity,
        drops=learner.drops.as_dict(),
        sequence_gaps=learner.sequences.gaps,
        duplicates=learner.sequences.duplicates,
        rows_total=algorithm.rows,
        env_steps=learner.env_steps,
    )
    return result


# -- one run and the benchmark ----------------------------------------------------------------


def run_once(
    mode: str,
    rows: int = 1000,
    publishers: int = 2,
    warmup_s: float = 1.0,
    window_s: float = 3.0,
    max_messages: int = 10**9,
    shm: bool = True,
    timeout_s: float = 120.0,
    placement: Placement = LOOPBACK,
    own_core: bool = False,
    receiver_target: Any = None,
) -> dict[str, Any]:
    """One measurement: router, receiver and publishers as fresh processes, placed by
    ``placement`` (the receiver beside the router, publisher ``i`` on ``placement.actor(i)``).
    ``own_core``: the receiver alone on one core, the router and publishers on the rest
    (:func:`bench._common.core_split`), as a learner on its own machine. ``receiver_target``: a
    receiver process function with :func:`receiver_main`'s arguments, which then takes ``mode``
    as its own (:mod:`bench.ingest_paths`)."""
    if receiver_target is None and mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}")
    split = core_split() if own_core else None
    receiver_cores, other_cores = split if split else (None, None)
    endpoint, router, router_stop = start_router(shm, placement=placement, cores=other_cores)
    results = SPAWN.Queue()
    go, stop = SPAWN.Event(), SPAWN.Event()
    receiver_ready = SPAWN.Event()
    receiver = process(
        receiver_target or receiver_main,
        (
            mode,
            endpoint,
            shm,
            rows,
            publishers * max_messages,
            warmup_s,
            window_s,
            receiver_ready,
            go,
            results,
            receiver_cores,
        ),
        f"bench-receiver-{mode}",
        placement.head_ns,
    )
    pubs_ready = [SPAWN.Event() for _ in range(publishers)]
    pubs = [
        process(
            publisher_main,
            (i, endpoint, shm, rows, max_messages, pubs_ready[i], go, stop, results, other_cores),
            f"bench-publisher-{i}",
            placement.actor(i),
        )
        for i in range(publishers)
    ]
    processes = [receiver, *pubs]
    try:
        receiver.start()
        wait_events([receiver_ready], timeout_s, processes)  # subscribed before anyone publishes
        for publisher in pubs:
            publisher.start()
        wait_events(pubs_ready, timeout_s, processes)
        go.set()
        collected: list[dict[str, Any]] = []
        deadline = time.monotonic() + warmup_s + window_s + timeout_s
        receiver_result: dict[str, Any] | None = None
        while receiver_result is None:
            try:
                item = results.get(timeout=0.2)
            except queue.Empty:
                if time.monotonic() > deadline:
                    raise TimeoutError("ingest benchmark did not finish in time") from None
                if receiver.exitcode not in (None, 0):
                    raise RuntimeError(f"receiver exited with {receiver.exitcode}") from None
                continue
            collected.append(item)
            if item["role"] == "receiver":
                receiver_result = item
        stop.set()
        while sum(1 for c in collected if c["role"] == "publisher") < publishers:
            try:
                collected.append(results.get(timeout=max(0.1, deadline - time.monotonic())))
            except queue.Empty:
                raise TimeoutError("publishers did not report") from None
    finally:
        stop.set()
        go.set()
        reap(processes)
        router_stop.set()
        reap([router])
    sent = [c for c in collected if c["role"] == "publisher"]
    receiver_result["published_messages"] = sum(c["messages"] for c in sent)
    receiver_result["payload_bytes"] = sent[0]["payload_bytes"] if sent else 0
    return receiver_result


# Where the processes run, and over what: (own_core, shm). "shared": every process anywhere on
# the machine's cores, as the bench always ran; the receiver's work then takes CPU from the
# publishers that feed it, which a learner on its own machine would not. "own_core": the
# receiver alone on one core. "own_core_tcp": the same without shared memory, the path between
# machines (and containers that do not share /dev/shm).
LAYOUTS = {"shared": (False, True), "own_core": (True, True), "own_core_tcp": (True, False)}


def run(
    quick: bool = False,
    repeats: int = 3,
    rows: int = 1000,
    publishers: int = 2,
    shm: bool = True,
    warmup_s: float | None = None,
    window_s: float | None = None,
    max_messages: int = 10**9,
) -> dict[str, Any]:
    """The benchmark: ``repeats`` runs of each path in each layout (:data:`LAYOUTS`; with
    ``shm`` off, only the ones without shared memory), interleaved; medians and their ratios.
    The top-level figures are the first layout's."""
    warmup_s = (0.5 if quick else 1.0) if warmup_s is None else warmup_s
    window_s = (1.5 if quick else 3.0) if window_s is None else window_s
    layouts = {
        name: (own_core, layout_shm)
        for name, (own_core, layout_shm) in LAYOUTS.items()
        if shm or not layout_shm
    }
    if core_split() is None:  # one core: no core of its own to give the receiver
        layouts = {name: how for name, how in layouts.items() if not how[0]}
    if not layouts:  # one core and shared memory off
        layouts = {"shared_tcp": (False, False)}
    measured: dict[str, dict[str, Any]] = {}
    for name, (own_core, layout_shm) in layouts.items():
        runs: dict[str, list[dict[str, Any]]] = {mode: [] for mode in MODES}
        for _ in range(repeats):
            for mode in MODES:
                runs[mode].append(
                    run_once(mode, rows, publishers, warmup_s, window_s, max_messages,
                             layout_shm, own_core=own_core)
                )  # fmt: skip
        measured[name] = _summary(runs, own_core, layout_shm)
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=SPAWN) as pool:
        cpu_cost = pool.submit(ingest_cpu_cost, rows).result(timeout=300)
    first = next(iter(measured.values()))
    return {
        "description": (
            f"{publishers} publisher processes -> 1 receiver process via a zenoh router "
            f"(clients, tcp loopback), TransitionBatch of {rows} rows x {OBS_DIM}-dim float32 obs, "
            "EXPERIENCE QoS (BLOCK); learner = ZenohBus.subscribe_inbox -> Inbox -> "
            "JobLearner.ingest "
            "(decode_message + validation, SequenceTracker, counting algorithm); raw = zenoh "
            "subscriber counting bytes; layouts: " + ", ".join(layouts)
        ),
        "rows_per_batch": rows,
        "publishers": publishers,
        "payload_bytes": first["runs"]["raw"][0]["payload_bytes"],
        "shm": first["shm"],
        "warmup_s": warmup_s,
        "window_s": window_s,
        "repeats": repeats,
        **{key: first[key] for key in ("learner_rows_per_s", "raw_rows_per_s", "ratio")},
        "target_ratio": 0.8,
        "learner_offered_messages_per_s": first["learner_offered_messages_per_s"],
        "learner_inbox_overflow": first["learner_inbox_overflow"],
        "layouts": measured,
        "single_thread_cost": cpu_cost,
    }


def _summary(runs: dict[str, list[dict[str, Any]]], own_core: bool, shm: bool) -> dict[str, Any]:
    learner = median([r["rows_per_s"] for r in runs["learner"]])
    raw = median([r["rows_per_s"] for r in runs["raw"]])
    return {
        "own_core": own_core,
        "shm": shm,
        "learner_rows_per_s": learner,
        "raw_rows_per_s": raw,
        "ratio": learner / raw if raw else float("nan"),
        "learner_offered_messages_per_s": median(
            [r["offered_messages_per_s"] for r in runs["learner"]]
        ),
        "learner_inbox_overflow": [r["inbox_overflow"] for r in runs["learner"]],
        # Payloads that arrived unreadable (none is sent so): counted, never fed.
        "learner_garbage": sum(r["drops"].get("garbage", 0) for r in runs["learner"]),
        "runs": runs,
    }
