"""The FastAPI application, built by a factory from its parts (no module-level state)."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from services.api.bridge import Bridge
from services.api.deps import AlgorithmCheck
from services.api.routes import dashboard, health, jobs
from services.api.store import Store
from services.common.settings import Settings
from shared.bus.interface import Bus


def create_app(
    settings: Settings,
    bus: Bus,
    store: Store,
    *,
    bridge: Bridge | None = None,
    algorithm_check: AlgorithmCheck | None = None,
) -> FastAPI:
    """The API over ``store`` and ``bus``; the bridge runs while the app's lifespan does.

    The caller owns ``bus`` and ``store`` and closes them after the app has shut down.
    ``algorithm_check(name, config)`` validates the algorithm section of submitted jobs.
    """
    if not settings.api_token:
        raise ValueError("the API needs settings.api_token (ZENRL_API_TOKEN); refusing to start")
    bridge = bridge if bridge is not None else Bridge(bus, store)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        bridge.start()
        try:
            yield
        finally:
            bridge.stop()

    app = FastAPI(title="zenrl", version="1", lifespan=lifespan)
    app.state.settings = settings
    app.state.store = store
    app.state.bridge = bridge
    app.state.algorithm_check = algorithm_check
    app.include_router(jobs.router)
    app.include_router(health.router)
    app.include_router(dashboard.router)
    app.mount("/static", StaticFiles(directory=dashboard.STATIC_DIR), name="static")
    return app
