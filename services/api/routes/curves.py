"""Several jobs' learning curves together: a sweep's seeds overlaid, their mean and its band."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, HTTPException, Query, status

from services.api.deps import StoreDep
from services.api.routes.jobs import first_received
from services.api.schemas import AggregatePublic, RunCurvePublic, XAxis, error_responses
from shared.curves import aggregate

router = APIRouter(prefix="/curves", tags=["curves"])

MAX_JOBS = 32
RESAMPLES = 1000
# One seed for every request: a live chart's band moves only when the curves do.
BOOTSTRAP_SEED = 0


@router.get(
    "/aggregate",
    response_model=AggregatePublic,
    responses=error_responses(404, 422),
    summary="Several jobs' curves, their mean and its bootstrap 95% band",
)
def aggregate_curves(
    store: StoreDep,
    job: Annotated[
        list[str],
        Query(
            min_length=1,
            max_length=MAX_JOBS,
            description="a job id; repeat it for each job (`?job=A&job=B`); a repeat counts once",
        ),
    ],
    x: Annotated[
        XAxis, Query(description="env steps, or wall time as on each job's curve")
    ] = "env_steps",
    points: Annotated[int, Query(ge=2, le=1000, description="x values on the grid")] = 200,
    window: Annotated[
        int, Query(ge=1, le=1000, description="episodes in each job's running mean")
    ] = 20,
) -> AggregatePublic:
    """Each job's episode returns, smoothed by a running mean of ``window`` episodes, read at
    ``points`` x values spread over the span that every job covers (the last value at or before
    each); their mean, and the percentile bootstrap 95% band of that mean, resampling jobs."""
    job_ids = list(dict.fromkeys(job))
    curves = []
    for job_id in job_ids:
        if store.get_job(job_id) is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no job {job_id!r}")
        episodes = store.episodes(job_id)
        if x == "env_steps":
            xs = [e["cum_env_steps"] for e in episodes]
        else:  # as on the job's own curve
            start = first_received(
                episodes, store.evaluations(job_id), store.learner_metrics(job_id)
            )
            xs = [e["received_at"] - start for e in episodes]
        curves.append((xs, [e["episode_return"] for e in episodes]))
    result = aggregate(
        curves,
        window=window,
        points=points,
        resamples=RESAMPLES,
        rng=np.random.default_rng(BOOTSTRAP_SEED),
    )
    return AggregatePublic(
        x_axis=x,
        window=window,
        resamples=RESAMPLES,
        x=result.x.tolist(),
        runs=[
            RunCurvePublic(job_id=job_id, values=values.tolist())
            for job_id, values in zip(job_ids, result.runs, strict=True)
        ],
        mean=result.mean.tolist(),
        ci95_low=result.low.tolist(),
        ci95_high=result.high.tolist(),
    )
