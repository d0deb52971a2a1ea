"""The FastAPI application, built by a factory from its parts (no module-level state)."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, HTTPException, Request, status
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from services.api.bridge import Bridge
from services.api.deps import AlgorithmCheck
from services.api.routes import actors, curves, dashboard, health, jobs, policies
from services.api.schemas import ErrorPublic, describe_request_errors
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
    app.add_middleware(BodySizeLimit, max_bytes=settings.api_max_body_bytes)
    app.add_exception_handler(RequestValidationError, request_validation_error)
    app.add_exception_handler(StarletteHTTPException, http_error)
    app.state.settings = settings
    app.state.store = store
    app.state.bridge = bridge
    app.state.algorithm_check = algorithm_check
    app.include_router(jobs.router)
    app.include_router(actors.router)
    app.include_router(policies.router)
    app.include_router(curves.router)
    app.include_router(health.router)
    app.include_router(dashboard.router)
    app.mount("/static", StaticFiles(directory=dashboard.STATIC_DIR), name="static")
    # Replacing ``app.openapi`` is FastAPI's documented way to change the document; mypy
    # flags any assignment to a method.
    app.openapi = _true_document(app.openapi)  # type: ignore[method-assign]
    return app


def _true_document(openapi: Callable[[], dict[str, Any]]) -> Callable[[], dict[str, Any]]:
    """FastAPI's document less two things it gets wrong for this API.

    Its own 422 (``HTTPValidationError``, an array ``detail``), which it adds to every route with
    a parameter, even a path string that cannot fail: the routes that can fail declare theirs as
    an ``ErrorPublic``. And bounds as floats: ``0.0``, and the int64 bound ``2**63`` written as
    ``9.223372036854776e+18``, which a client may well read as 9223372036854776000.
    """
    fastapi_422 = {"$ref": "#/components/schemas/HTTPValidationError"}

    def document() -> dict[str, Any]:
        schema = openapi()  # cached by FastAPI: a later call finds it done already
        for operation in (op for path in schema["paths"].values() for op in path.values()):
            responses = operation.get("responses", {})
            json_422 = responses.get("422", {}).get("content", {}).get("application/json", {})
            if json_422.get("schema") == fastapi_422:
                del responses["422"]
        for name in ("HTTPValidationError", "ValidationError"):
            schema.get("components", {}).get("schemas", {}).pop(name, None)
        _integral_bounds_as_ints(schema)
        return schema

    return document


_BOUNDS = ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum")


def _integral_bounds_as_ints(node: Any) -> None:
    if isinstance(node, dict):
        for key, value in node.items():
            if key in _BOUNDS and isinstance(value, float) and value.is_integer():
                node[key] = int(value)
            else:
                _integral_bounds_as_ints(value)
    elif isinstance(node, list):
        for item in node:
            _integral_bounds_as_ints(item)


async def request_validation_error(_: Request, exc: Exception) -> JSONResponse:
    """422 with the one-line ``detail`` that the routes' own 422s have, not FastAPI's list."""
    assert isinstance(exc, RequestValidationError)
    error = ErrorPublic(detail=describe_request_errors(exc.errors()))
    return JSONResponse(error.model_dump(), status_code=status.HTTP_422_UNPROCESSABLE_CONTENT)


async def http_error(request: Request, exc: Exception) -> Response:
    """FastAPI's answer, but a 405's Allow names the methods of every route on the path: Starlette
    names only those of the first route it tried (``GET /jobs`` and ``POST /jobs`` are two)."""
    assert isinstance(exc, StarletteHTTPException)
    if exc.status_code == status.HTTP_405_METHOD_NOT_ALLOWED:
        methods = {
            method
            for route in request.app.router.routes
            if route.matches(request.scope)[0] is not Match.NONE
            for method in getattr(route, "methods", None) or ()
        }
        allow = {"Allow": ", ".join(sorted(methods))}
        exc = StarletteHTTPException(exc.status_code, exc.detail, {**(exc.headers or {}), **allow})
    return await http_exception_handler(request, exc)


class BodyTooLarge(HTTPException):
    def __init__(self, max_bytes: int) -> None:
        # The rest of the body is never read: the connection cannot carry another request.
        super().__init__(
            status.HTTP_413_CONTENT_TOO_LARGE,
            detail=f"request body over {max_bytes} bytes",
            headers={"Connection": "close"},
        )


class BodySizeLimit:
    """413 for a request body over ``max_bytes``: at once when its Content-Length says so, else
    as soon as the chunks received add up to more, so that no more than that is ever read.

    Raised from ``receive``, ``BodyTooLarge`` is an ``HTTPException``, which FastAPI passes on to
    its exception handlers while reading a body; any that escapes is answered here.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if (_content_length(scope) or 0) > self.max_bytes:
            await self._refuse(scope, receive, send)
            return
        received = 0
        response_started = False

        async def receive_within_limit() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise BodyTooLarge(self.max_bytes)
            return message

        async def send_noting_start(message: Message) -> None:
            nonlocal response_started
            response_started = response_started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive_within_limit, send_noting_start)
        except BodyTooLarge:
            if response_started:
                raise
            await self._refuse(scope, receive, send)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send) -> None:
        exc = BodyTooLarge(self.max_bytes)
        error = ErrorPublic(detail=exc.detail)
        response = JSONResponse(error.model_dump(), exc.status_code, headers=exc.headers)
        await response(scope, receive, send)


def _content_length(scope: Scope) -> int | None:
    try:
        return int(Headers(scope=scope)["content-length"])
    except (KeyError, ValueError):
        return None  # none, or not a number (which a real server has refused already)
