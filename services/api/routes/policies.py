"""A job's policy file, for download: the learner's final weights, or its latest checkpoint's."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status
from fastapi.responses import FileResponse

from services.api.deps import JobDep, SettingsDep
from services.api.policies import policy_file
from services.api.schemas import ErrorPublic

router = APIRouter(prefix="/jobs", tags=["jobs"])


@router.get(
    "/{job_id}/policy",
    response_class=FileResponse,
    responses={
        200: {
            "description": "an encoded `weights` message (msgpack), as `policy_file` in the job "
            "describes it; `zenrl eval --policy checkpoint:FILE` plays it",
            "content": {"application/octet-stream": {"schema": {"type": "string"}}},
        },
        404: {
            "model": ErrorPublic,
            "description": "no such job, or no policy file of it where the API can read it",
        },
    },
    summary="Download a job's policy file",
)
def get_policy(job: JobDep, settings: SettingsDep) -> FileResponse:
    path = policy_file(settings.checkpoint_root, job.id)
    if path is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            detail=f"job {job.id!r} has no policy file yet: the learner writes one at its first "
            "checkpoint, under the var directory the API reads (ZENRL_VAR_DIR/checkpoints)",
        )
    return FileResponse(
        path, media_type="application/octet-stream", filename=f"{job.id}-{path.name}"
    )
