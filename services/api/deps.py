"""Dependencies of the route handlers, each declared once as an ``Annotated`` alias."""

from __future__ import annotations

import secrets
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from services.api.bridge import Bridge
from services.api.store import JobRecord, Store
from services.common.settings import Settings

# Checks an algorithm's config table: (algorithm name, config) -> None, raising
# pydantic.ValidationError or ValueError. The learner's algorithm registry provides one.
AlgorithmCheck = Callable[[str, dict[str, Any]], None]


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> Store:
    return request.app.state.store


def get_bridge(request: Request) -> Bridge:
    return request.app.state.bridge


def get_algorithm_check(request: Request) -> AlgorithmCheck | None:
    return request.app.state.algorithm_check


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[Store, Depends(get_store)]
BridgeDep = Annotated[Bridge, Depends(get_bridge)]
AlgorithmCheckDep = Annotated[AlgorithmCheck | None, Depends(get_algorithm_check)]

_bearer = HTTPBearer(auto_error=False, description="the deployment's ZENRL_API_TOKEN")


def require_token(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """401 unless the request carries ``Authorization: Bearer <api_token>``."""
    given = credentials.credentials.encode() if credentials else b""
    if not credentials or not secrets.compare_digest(given, settings.api_token.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            detail="missing or wrong bearer token",
            headers={"WWW-Authenticate": "Bearer"},
        )


Authorized = Annotated[None, Depends(require_token)]


def get_job(job_id: str, store: StoreDep) -> JobRecord:
    job = store.get_job(job_id)
    if job is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no job {job_id!r}")
    return job


JobDep = Annotated[JobRecord, Depends(get_job)]
