"""What the bus benchmarks share: a zenoh router in its own process, client settings, cleanup,
and where each process runs (:class:`Placement`).

Every benchmark process is started with the ``spawn`` method, so that no process inherits
another's zenoh session (or torch threads) and each has its own GIL. A process placed in a
network namespace enters it first thing, before it opens any socket, so every thread zenoh
starts afterwards lives there too.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import socket
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from multiprocessing.context import SpawnContext, SpawnProcess
from multiprocessing.synchronize import Event
from typing import Any

from services.common.settings import Settings

SPAWN: SpawnContext = mp.get_context("spawn")


CLONE_NEWNET = 0x40000000  # <linux/sched.h>


@dataclass(frozen=True)
class Placement:
    """Where a benchmark's processes run. The default, :data:`LOOPBACK`: all on this host's
    loopback. Across namespaces (``bench/netns_bus.py``): the router and the learner side in the
    head's namespace, the router listening on ``router_address``, and actor ``i`` in the
    namespace ``actor_ns[i % len(actor_ns)]``; ``None`` is this process's own namespace."""

    router_address: str = "127.0.0.1"
    head_ns: str | None = None
    actor_ns: tuple[str | None, ...] = (None,)

    def actor(self, index: int) -> str | None:
        return self.actor_ns[index % len(self.actor_ns)]


LOOPBACK = Placement()


def enter_netns(name: str) -> None:
    """Move the calling thread into the network namespace ``ip netns`` calls ``name``."""
    fd = os.open(f"/run/netns/{name}", os.O_RDONLY)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.setns(fd, CLONE_NEWNET) != 0:
            errno = ctypes.get_errno()
            raise OSError(errno, f"setns into {name}: {os.strerror(errno)}")
    finally:
        os.close(fd)


def _in_namespace(ns: str | None, target: Callable[..., None], args: tuple[Any, ...]) -> None:
    if ns is not None:
        enter_netns(ns)
    target(*args)


def process(
    target: Callable[..., None], args: tuple[Any, ...], name: str, ns: str | None = None
) -> SpawnProcess:
    """A spawned (not started) process that runs ``target(*args)`` in namespace ``ns``."""
    return SPAWN.Process(target=_in_namespace, args=(ns, target, args), name=name)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def client_settings(router: str, shm: bool) -> Settings:
    """A client of the benchmark's router (``tcp/ADDRESS:PORT``), as every service of the real
    stack is."""
    return Settings(mode="client", connect=(router,), shm=shm)


def pin_to(cores: frozenset[int] | None) -> None:
    """Keep this process (and the threads it starts from now on) on ``cores``; None: anywhere."""
    if cores:
        os.sched_setaffinity(0, cores)


def core_split() -> tuple[frozenset[int], frozenset[int]] | None:
    """``(receiver's core, everyone else's)``: the first core of this process's set for the
    receiver, the rest for the others, as a learner has its machine to itself. None on a
    one-core machine."""
    allowed = sorted(os.sched_getaffinity(0))
    if len(allowed) < 2:
        return None
    return frozenset(allowed[:1]), frozenset(allowed[1:])


def router_main(
    router: str, shm: bool, ready: Event, stop: Event, cores: frozenset[int] | None = None
) -> None:
    """A zenoh router listening on ``router`` until ``stop`` is set (on ``cores``, if given)."""
    from services.common.zenoh_bus import ZenohBus

    pin_to(cores)
    bus = ZenohBus(Settings(mode="router", listen=(router,), shm=shm))
    try:
        ready.set()  # zenoh.open returns with its listeners bound
        stop.wait()
    finally:
        bus.close()


def start_router(
    shm: bool,
    timeout: float = 30.0,
    placement: Placement = LOOPBACK,
    cores: frozenset[int] | None = None,
) -> tuple[str, SpawnProcess, Event]:
    """Start a router process on a free port; returns ``(endpoint, process, stop)``."""
    router = f"tcp/{placement.router_address}:{free_port()}"
    ready, stop = SPAWN.Event(), SPAWN.Event()
    args = (router, shm, ready, stop, cores)
    started = process(router_main, args, "bench-router", placement.head_ns)
    started.start()
    wait_events([ready], timeout, [started])
    return router, started, stop


def wait_events(events: Iterable[Event], timeout: float, processes: Sequence[SpawnProcess]) -> None:
    """Wait for every event, failing early when one of ``processes`` has died."""
    deadline = time.monotonic() + timeout
    for event in events:
        while not event.wait(0.05):
            dead = [p for p in processes if p.exitcode is not None and p.exitcode != 0]
            if dead:
                raise RuntimeError(
                    "benchmark process failed: "
                    + ", ".join(f"{p.name} exit {p.exitcode}" for p in dead)
                )
            if time.monotonic() >= deadline:
                raise TimeoutError(f"benchmark processes not ready within {timeout:.0f} s")


def reap(processes: Sequence[SpawnProcess], timeout: float = 10.0) -> None:
    """Join each process; terminate (then kill) any still running after ``timeout``."""
    deadline = time.monotonic() + timeout
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
    for process in processes:
        if process.is_alive():
            process.terminate()
            process.join(3.0)
        if process.is_alive():
            process.kill()
            process.join(3.0)


def percentile(values: Sequence[float], q: float) -> float:
    """Linear-interpolated percentile (``q`` in 0..100) of a non-empty sequence."""
    ordered = sorted(values)
    if not ordered:
        raise ValueError("percentile of nothing")
    pos = (len(ordered) - 1) * q / 100.0
    low = int(pos)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (pos - low)


def median(values: Sequence[float]) -> float:
    return float(statistics.median(values))


def rounded(value: Any, digits: int = 3) -> Any:
    return round(value, digits) if isinstance(value, float) else value
