"""Run the API: open the store (retrying until it is ready), build the app, serve it with uvicorn.

``run_api`` blocks until SIGINT/SIGTERM (on the main thread) or ``ApiServer.stop()``, then returns
normally. In-process users (tests, an embedded stack) use :class:`ApiServer`: ``start()`` serves on
a background thread and returns once the port is bound and the bus bridge runs; ``stop()`` shuts
it down gracefully (the bridge records what it has queued, then the store is closed).
"""

from __future__ import annotations

import contextlib
import logging
import signal
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import uvicorn

from services.api.app import create_app
from services.api.deps import AlgorithmCheck
from services.api.store import Store
from services.common.settings import Settings
from shared.bus.interface import Bus

log = logging.getLogger(__name__)


def open_store(path: Path, attempts: int = 10, delay_s: float = 0.5) -> Store:
    """Open the store, retrying while the database is locked or its directory not yet there."""
    for attempt in range(1, attempts + 1):
        try:
            return Store(path)
        except (sqlite3.OperationalError, OSError) as exc:
            if attempt == attempts:
                raise
            log.warning("store %s not ready (%s), retry %d/%d", path, exc, attempt, attempts)
            time.sleep(delay_s)
    raise AssertionError("unreachable")


class _Uvicorn(uvicorn.Server):
    """uvicorn that returns from ``run()`` after SIGINT/SIGTERM instead of re-raising the signal,
    so that ``run_api``'s caller gets to close the store and the bus."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        signals = (signal.SIGINT, signal.SIGTERM)
        previous = {sig: signal.signal(sig, self.handle_exit) for sig in signals}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)


class ApiServer:
    """The API served by uvicorn in this process, on ``settings.api_host:api_port``."""

    def __init__(
        self, settings: Settings, bus: Bus, algorithm_check: AlgorithmCheck | None = None
    ) -> None:
        self.settings = settings
        self.store = open_store(settings.store_path)
        try:
            self.app = create_app(settings, bus, self.store, algorithm_check=algorithm_check)
        except BaseException:
            self.store.close()
            raise
        config = uvicorn.Config(
            self.app,
            host=settings.api_host,
            port=settings.api_port,
            lifespan="on",
            log_config=None,  # keep the process's logging setup
            log_level=settings.log_level.lower(),
            access_log=False,  # the dashboard polls every 2 s
            # Over TLS the bearer token and job specs cannot be read off the wire.
            ssl_certfile=settings.api_tls_cert or None,
            ssl_keyfile=settings.api_tls_key or None,
        )
        self._server = _Uvicorn(config)
        self._thread: threading.Thread | None = None

    @property
    def started(self) -> bool:
        """True once the port is bound and the bus bridge runs."""
        return bool(self._server.started)

    @property
    def port(self) -> int:
        """The bound port (useful with ``api_port=0``); valid once started."""
        return int(self._server.servers[0].sockets[0].getsockname()[1])

    @property
    def url(self) -> str:
        scheme = "https" if self.settings.api_tls else "http"
        return f"{scheme}://{self.settings.api_host}:{self.port}"

    def serve(self) -> None:
        """Serve on this thread until stopped; closes the store at the end."""
        try:
            self._server.run()
        finally:
            self.store.close()

    def start(self, timeout: float = 15.0) -> ApiServer:
        """Serve on a background thread; returns once ready, RuntimeError if startup failed."""
        self._thread = threading.Thread(target=self.serve, name="api-server", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"the API did not start on {self.settings.base_url}")
            time.sleep(0.02)
        log.info("API listening on %s", self.url)
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Ask uvicorn to finish (safe from any thread) and wait for a background server."""
        self._server.should_exit = True
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)


def run_api(settings: Settings, bus: Bus, algorithm_check: AlgorithmCheck | None = None) -> None:
    """Serve the API until SIGINT/SIGTERM; the caller owns (and closes) ``bus``."""
    ApiServer(settings, bus, algorithm_check).serve()
