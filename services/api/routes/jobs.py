"""Jobs: submit, list, inspect, follow the learning curve, stop."""

from __future__ import annotations

import csv
import io
import secrets
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, Response, status
from pydantic import ValidationError

from services.api.bridge import Bridge
from services.api.deps import (
    AlgorithmCheck,
    AlgorithmCheckDep,
    Authorized,
    BridgeDep,
    JobDep,
    SettingsDep,
    StoreDep,
)
from services.api.policies import FINAL, policy_file
from services.api.schemas import (
    CurvePublic,
    EpisodePoint,
    EvaluationPoint,
    JobCreate,
    JobPublic,
    LearnerMetricsPoint,
    PolicyFilePublic,
    describe_errors,
    error_responses,
)
from services.api.store import TERMINAL_STATES, JobRecord, Store
from shared.bus.messages import Control, JobSpec, spec_problem
from shared.experiment import Experiment, parse_experiment

router = APIRouter(prefix="/jobs", tags=["jobs"])

CSV_HEADER = ("series", "env_steps", "value", "ci95", "weights_version", "actor_id", "policy")


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=JobPublic,
    responses=error_responses(400, 401, 413, 422),
    summary="Submit a job",
)
def create_job(
    _: Authorized,
    body: JobCreate,
    store: StoreDep,
    bridge: BridgeDep,
    check: AlgorithmCheckDep,
    settings: SettingsDep,
) -> JobPublic:
    experiment = _validate(body, check)
    # 55 + 1 + 8 characters keeps the id within the 64 that a key segment allows.
    job_id = f"{experiment.name[:55]}-{secrets.token_hex(4)}"
    spec = experiment.model_dump(mode="json")
    job = store.create_job(job_id, experiment.name, spec)
    bridge.send_control(Control(job_id=job.id, command="start", spec=JobSpec(job.id, spec)))
    return to_public(job, bridge, settings.checkpoint_root)


def node_of(instance_id: str) -> str:
    """The host label an instance id names (``<role>-<label>-<8 hex>``; no label: "")."""
    role, _, rest = instance_id.partition("-")
    label, _, suffix = rest.rpartition("-")
    return label if len(suffix) == 8 else ""


@router.get("", response_model=list[JobPublic], summary="List jobs")
def list_jobs(store: StoreDep, bridge: BridgeDep, settings: SettingsDep) -> list[JobPublic]:
    """All jobs, newest first."""
    return [to_public(job, bridge, settings.checkpoint_root) for job in store.list_jobs()]


@router.get(
    "/{job_id}", response_model=JobPublic, responses=error_responses(404), summary="Get a job"
)
def get_job(job: JobDep, bridge: BridgeDep, settings: SettingsDep) -> JobPublic:
    return to_public(job, bridge, settings.checkpoint_root)


@router.get(
    "/{job_id}/curve",
    response_model=CurvePublic,
    responses={
        200: {
            "description": "the curve as JSON, or as CSV with `format=csv`",
            "content": {"text/csv": {"schema": {"type": "string"}}},
        },
        **error_responses(404, 422),
    },
    summary="Get a job's learning curve",
)
def get_curve(
    job: JobDep,
    store: StoreDep,
    fmt: Annotated[Literal["json", "csv"], Query(alias="format")] = "json",
) -> CurvePublic | Response:
    curve = _curve(store, job.id)
    if fmt == "json":
        return curve
    headers = {"Content-Disposition": f'attachment; filename="{job.id}-curve.csv"'}
    return Response(_csv(curve), media_type="text/csv", headers=headers)


@router.get(
    "/{job_id}/metrics",
    response_model=list[LearnerMetricsPoint],
    responses=error_responses(404),
    summary="Get a job's learner metrics, update by update",
)
def get_learner_metrics(job: JobDep, store: StoreDep) -> list[LearnerMetricsPoint]:
    """The learner's metrics after each update it reported, in update order (what `zenrl
    export --tensorboard` writes as the `learner/...` scalars)."""
    updates = store.learner_metrics(job.id)
    start = first_received(store.episodes(job.id), store.evaluations(job.id), updates)
    return [
        LearnerMetricsPoint(
            updates=row["updates"],
            env_steps=row["env_steps"],
            wall_time_s=row["received_at"] - start,
            received_at=datetime.fromtimestamp(row["received_at"], UTC),
            metrics=row["metrics"],
        )
        for row in updates
    ]


@router.post(
    "/{job_id}/stop",
    response_model=JobPublic,
    responses=error_responses(401, 404, 409, 413),
    summary="Stop a job",
)
def stop_job(
    _: Authorized, job: JobDep, store: StoreDep, bridge: BridgeDep, settings: SettingsDep
) -> JobPublic:
    """A queued job stops at once; a running one when its learner confirms."""
    if job.state in TERMINAL_STATES:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=f"job {job.id!r} is {job.state}")
    bridge.send_control(Control(job_id=job.id, command="stop", reason="stopped through the API"))
    return to_public(store.request_stop(job.id) or job, bridge, settings.checkpoint_root)


def to_public(job: JobRecord, bridge: Bridge, checkpoint_root: Path) -> JobPublic:
    """A job as clients see it: the stored record plus what the bridge knows live, and the
    policy file the learner wrote where the API can read it."""
    members = bridge.members(job.id)
    budget = job.spec["budget"]["env_steps"]
    return JobPublic.model_validate(
        dict(
            id=job.id,
            name=job.name,
            task=job.spec["task"],
            algorithm=job.spec["algorithm"]["name"],
            state=job.state,
            phase=job.phase,
            progress=max(0.0, min(1.0, job.env_steps / budget)),
            env_steps=job.env_steps,
            episodes=job.episodes,
            updates=job.updates,
            weights_version=job.weights_version,
            actors_alive=members["actor"],
            actor_nodes={actor: node_of(actor) for actor in members["actor"]},
            learners_alive=members["learner"],
            evaluators_alive=members["evaluator"],
            dropped=bridge.dropped_total(job.id),
            services=[
                {**row, "updated_at": datetime.fromtimestamp(row["updated_at"], UTC)}
                for row in bridge.store.service_stats(job.id)
            ],
            metrics=job.metrics,
            last_evaluation=job.last_evaluation,
            final_evaluation=job.final_evaluation,
            message=job.message,
            policy_file=_policy_public(checkpoint_root, job.id),
            experiment=job.spec,
            created_at=datetime.fromtimestamp(job.created_at, UTC),
            updated_at=datetime.fromtimestamp(job.updated_at, UTC),
        )
    )


def _policy_public(checkpoint_root: Path, job_id: str) -> PolicyFilePublic | None:
    path = policy_file(checkpoint_root, job_id)
    try:
        size = path.stat().st_size if path is not None else None
    except OSError:  # replaced or removed since it was found
        size = None
    if path is None or size is None:
        return None
    return PolicyFilePublic(name=path.name, final=path.name == FINAL, size_bytes=size)


def _validate(body: JobCreate, check: AlgorithmCheck | None) -> Experiment:
    """The experiment with overrides applied, or 422 with a detail that names the bad field.

    Beyond the experiment schema, the spec must be one that every service can decode from the
    bus (``spec_problem``: int64 integers, finite floats, bounded depth, strings and lists).
    """
    data = body.experiment_data()
    # The raw input first: JSON mode would write inf and NaN as null, hiding them, and pydantic
    # cannot even serialise a table nested hundreds deep.
    problem = spec_problem(data)
    if problem:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, problem)
    try:
        experiment = parse_experiment(data)
    except ValidationError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, describe_errors(exc)) from None
    problem = spec_problem(experiment.model_dump(mode="json"))  # defaults included
    if problem:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, problem)
    if check is not None:
        try:
            check(experiment.algorithm.name, experiment.algorithm.config)
        except ValidationError as exc:  # before ValueError: it is one
            detail = describe_errors(exc, prefix="algorithm.config")
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail) from None
        except (KeyError, ValueError) as exc:
            detail = f"algorithm: {exc.args[0] if exc.args else exc}"
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail) from None
    return experiment


def first_received(*results: list[dict[str, Any]]) -> float:
    """When the API received the first of a job's results (episodes, evaluations, learner
    updates: rows with ``received_at``): where
    its wall time starts, so that a job that waited in the queue compares with one that did
    not. 0.0 when there are none."""
    return min((row["received_at"] for rows in results for row in rows), default=0.0)


def _curve(store: Store, job_id: str) -> CurvePublic:
    rows, evaluations_received = store.episodes(job_id), store.evaluations(job_id)
    # The learner's updates too: its first status may reach the API before the first episode,
    # and the metrics' wall times (GET /jobs/{id}/metrics) count from the same start.
    start = first_received(rows, evaluations_received, store.learner_metrics(job_id))
    episodes = [
        EpisodePoint(env_steps=row["cum_env_steps"], wall_time_s=row["received_at"] - start, **row)
        for row in rows
    ]
    evaluations = [
        EvaluationPoint(
            env_steps=evaluation["env_steps"],
            wall_time_s=evaluation["received_at"] - start,
            weights_version=evaluation["weights_version"],
            phase=evaluation["phase"],
            **{k: row[k] for k in ("mean_return", "ci95_return", "success_rate", "policy")},
        )
        for evaluation in evaluations_received
        for row in evaluation["rows"]
    ]
    return CurvePublic(episodes=episodes, evaluations=evaluations)


def _csv(curve: CurvePublic) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_HEADER)
    for e in curve.episodes:
        writer.writerow(
            ("episode", e.env_steps, e.episode_return, "", e.policy_version, e.actor_id, "")
        )
    for v in curve.evaluations:
        row = (v.env_steps, v.mean_return, v.ci95_return, v.weights_version, "", v.policy)
        writer.writerow(("evaluation", *row))
    return out.getvalue()
