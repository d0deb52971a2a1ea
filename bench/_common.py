"""What the bus benchmarks share: a zenoh router in its own process, client settings, cleanup.

Every benchmark process is started with the ``spawn`` method, so that no process inherits
another's zenoh session (or torch threads) and each has its own GIL.
"""

from __future__ import annotations

import multiprocessing as mp
import socket
import statistics
import time
from collections.abc import Iterable, Sequence
from multiprocessing.context import SpawnContext, SpawnProcess
from multiprocessing.synchronize import Event
from typing import Any

from services.common.settings import Settings

SPAWN: SpawnContext = mp.get_context("spawn")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def router_settings(port: int, shm: bool) -> Settings:
    return Settings(mode="router", listen=(f"tcp/127.0.0.1:{port}",), shm=shm)


def client_settings(port: int, shm: bool) -> Settings:
    """A client of the benchmark's router, as every service of the real stack is."""
    return Settings(mode="client", connect=(f"tcp/127.0.0.1:{port}",), shm=shm)


def router_main(port: int, shm: bool, stop: Event) -> None:
    """A zenoh router on ``tcp/127.0.0.1:port`` until ``stop`` is set."""
    from services.common.zenoh_bus import ZenohBus

    bus = ZenohBus(router_settings(port, shm))
    try:
        stop.wait()
    finally:
        bus.close()


def wait_port(port: int, timeout: float, process: SpawnProcess | None = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process is not None and not process.is_alive():
            raise RuntimeError(f"router process exited with {process.exitcode}")
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"no zenoh router listening on {port} within {timeout:.0f} s")


def start_router(shm: bool, timeout: float = 30.0) -> tuple[int, SpawnProcess, Event]:
    """Start a router process on a free loopback port; returns ``(port, process, stop)``."""
    port = free_port()
    stop = SPAWN.Event()
    process = SPAWN.Process(target=router_main, args=(port, shm, stop), name="bench-router")
    process.start()
    wait_port(port, timeout, process)
    return port, process, stop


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
