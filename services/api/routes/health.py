"""Liveness and readiness: 503 while the bus bridge is not running."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from services.api.bridge import UNKNOWN_JOB
from services.api.deps import BridgeDep, StoreDep
from services.api.schemas import HealthPublic

router = APIRouter(tags=["health"])


@router.get(
    "/healthz",
    response_model=HealthPublic,
    responses={503: {"model": HealthPublic, "description": "the bus bridge is not running"}},
)
def healthz(response: Response, store: StoreDep, bridge: BridgeDep) -> HealthPublic:
    running = bridge.running
    if not running:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return HealthPublic(
        status="ok" if running else "unavailable",
        bridge_running=running,
        jobs_active=len(store.active_jobs()),
        inbox_depth=bridge.queue_depth(),
        dropped_unknown_job=bridge.dropped_total(UNKNOWN_JOB),
    )
