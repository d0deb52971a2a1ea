"""Liveness and readiness: 503 while the bus bridge is not running."""

from __future__ import annotations

import collections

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
        dropped_unknown_job=_sum(store.api_drops(UNKNOWN_JOB), bridge.dropped(UNKNOWN_JOB)),
    )


def _sum(*counts: dict[str, int]) -> dict[str, int]:
    total: collections.Counter[str] = collections.Counter()
    for count in counts:
        total.update(count)
    return dict(total)
