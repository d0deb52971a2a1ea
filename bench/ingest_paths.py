"""``python -m bench.ingest_paths [--repeats N]``: where the learner's ingest over shared memory
loses against raw zenoh, path by path (a diagnosis for :mod:`bench.ingest`, not in ``make bench``).

The receiver runs alone on one core over shared memory, fed by :mod:`bench.ingest`'s two
publishers (the ``own_core`` layout). Each path is its own run of fresh processes, alternating
with raw runs so that the machine's drift reaches both alike:

- ``raw``: :mod:`bench.ingest`'s raw path, a zenoh callback counting bytes;
- ``handoff``: the learner's own hand-off, ``ZenohBus.subscribe_inbox`` into an
  :class:`~shared.bus.inbox.Inbox` that the main loop takes and drains as
  ``JobLearner.ingest_pending`` does, each payload counted and not decoded: what any decoder
  behind this hand-off could reach at best;
- ``polled``: no callback; a zenoh FIFO channel that the main loop polls (``try_recv``), each
  payload copied out and counted: the same bound without the hand-off between threads;
- ``polled_learner``: the polled channel feeding the real ``JobLearner.ingest``.

Prints each path's median rows/s and its ratio over raw's.
"""

from __future__ import annotations

import argparse
import time
from multiprocessing.synchronize import Event
from typing import Any

from bench._common import median
from bench.ingest import measure_window, receiver_session, run_once
from bench.ingest_job import JOB_ID, make_job_learner
from shared.bus import keys
from shared.bus.inbox import Inbox

PATHS = ("handoff", "polled", "polled_learner")
POLL_BATCH = 64  # payloads taken per loop pass at most, so the window's clock is read often


def paths_receiver(
    path: str,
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
    """A receiver for :func:`bench.ingest.run_once` (its ``receiver_target``)."""
    with receiver_session(router, shm, cores) as (bus, checkpoint_root):
        learner = make_job_learner(bus, checkpoint_root) if path == "polled_learner" else None
        step, close, overflow, counts = _path(path, bus, learner, rows)
        result = measure_window(
            lambda: (counts["rows"], counts["messages"], 0),
            lambda: counts["messages"] + overflow(),
            expected_messages,
            warmup_s,
            window_s,
            ready,
            go,
            step,
        )
        close()
        drops = learner.drops.as_dict() if learner is not None else {}
        result.update(role="receiver", mode=path, overflow=overflow(), drops=drops)
        results.put(result)


def _path(path: str, bus: Any, learner: Any, rows: int) -> tuple[Any, Any, Any, dict[str, int]]:
    """The receive loop's step, its close, its overflow count and its counters, for ``path``:
    each payload counted, or fed to ``learner`` when there is one."""
    import zenoh

    counts = {"rows": 0, "messages": 0}

    def accept(key: str, payload: bytes) -> None:
        if learner is None:
            counts["rows"] += rows
            counts["messages"] += 1
        else:
            learner.ingest(key, payload)
            counts["rows"], counts["messages"] = learner.algorithm.rows, learner.algorithm.batches

    key = keys.transitions(JOB_ID)
    if path == "handoff":
        inbox = Inbox(capacity=256)
        handle = bus.subscribe_inbox(key, inbox)

        def take() -> None:
            item = inbox.take(0.05)
            if item is not None:
                accept(*item)
                for queued in inbox.drain(POLL_BATCH):
                    accept(*queued)

        return take, handle.close, lambda: inbox.overflow, counts
    if path in ("polled", "polled_learner"):
        subscriber = bus.session.declare_subscriber(key, zenoh.handlers.FifoChannel(256))

        def poll() -> None:
            for _ in range(POLL_BATCH):
                sample = subscriber.try_recv()
                if sample is None:
                    time.sleep(0.0002)
                    return
                accept(str(sample.key_expr), sample.payload.to_bytes())

        # A full channel blocks zenoh's receive thread (back-pressure): nothing overflows.
        return poll, subscriber.undeclare, lambda: 0, counts
    raise ValueError(f"unknown path {path!r}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.ingest_paths", description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    measured: dict[str, list[float]] = {"raw": [], **{path: [] for path in PATHS}}
    for _ in range(args.repeats):
        for path in PATHS:
            for name in ("raw", path):
                target = None if name == "raw" else paths_receiver
                result = run_once(name, own_core=True, shm=True, receiver_target=target)
                measured[name].append(result["rows_per_s"])
    raw = median(measured["raw"])
    print("receiver on its own core, shared memory, 2 publishers, 1000-row batches")
    for name, values in measured.items():
        shown = ", ".join(f"{v / 1e6:.1f}" for v in values)
        print(
            f"{name:>15}: median {median(values) / 1e6:.2f}M rows/s ({shown}), "
            f"{median(values) / raw:.2f} of raw"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
