"""A job's actors: where each runs, how fast it steps, and when the API last heard from it."""

from __future__ import annotations

import collections
from collections.abc import Sequence
from datetime import UTC, datetime

from fastapi import APIRouter

from services.api.deps import BridgeDep, JobDep, StoreDep
from services.api.routes.jobs import node_of
from services.api.schemas import ACTOR_RATE_WINDOW_S, ActorPublic, error_responses

router = APIRouter(prefix="/jobs", tags=["jobs"])


@router.get(
    "/{job_id}/actors",
    response_model=list[ActorPublic],
    responses=error_responses(404),
    summary="List a job's actors",
)
def list_actors(job: JobDep, store: StoreDep, bridge: BridgeDep) -> list[ActorPublic]:
    """Every actor that holds the job's token now, or sent it episodes or counts, by id."""
    alive = set(bridge.members(job.id)["actor"])
    received: dict[str, list[tuple[float, int]]] = collections.defaultdict(list)
    for row in store.episodes(job.id):
        received[row["actor_id"]].append((row["received_at"], row["length"]))
    reported = {
        row["instance_id"]: row["updated_at"]
        for row in store.service_stats(job.id)
        if row["role"] == "actor"
    }
    actors = []
    for actor_id in sorted(alive | received.keys() | reported.keys()):
        episodes = received.get(actor_id, [])
        heard = [t for t, _ in episodes] + ([reported[actor_id]] if actor_id in reported else [])
        actors.append(
            ActorPublic(
                actor_id=actor_id,
                node=node_of(actor_id),
                alive=actor_id in alive,
                episodes=len(episodes),
                env_steps=sum(length for _, length in episodes),
                steps_per_s=steps_per_s(episodes, ACTOR_RATE_WINDOW_S),
                last_seen=datetime.fromtimestamp(max(heard), UTC) if heard else None,
            )
        )
    return actors


def steps_per_s(received: Sequence[tuple[float, int]], window_s: float) -> float | None:
    """Env steps per second from (time received, length) of an actor's episodes: over those of
    the last ``window_s`` before its last one, and at least its last two. An episode's steps
    were taken before it arrived, so the first one's are left out: they belong to the time
    before the span starts."""
    if len(received) < 2:
        return None
    ordered = sorted(received)
    last = ordered[-1][0]
    first = next(i for i, (t, _) in enumerate(ordered) if t >= last - window_s)
    first = min(first, len(ordered) - 2)
    span = last - ordered[first][0]
    if span <= 0:  # arrived together (taken from a log after an API restart): no rate to tell
        return None
    return sum(length for _, length in ordered[first + 1 :]) / span
