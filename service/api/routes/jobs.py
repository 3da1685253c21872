"""Training jobs: list, poll, cancel."""

from __future__ import annotations

from typing import Optional

from fastapi import APIRouter, Query, Response

from ..auth import MANAGE
from ..deps import JobsDep
from ..errors import responses
from ..schemas import Job, JobList, JobStatus

router = APIRouter(prefix="/jobs", tags=["jobs"], dependencies=[MANAGE],
                   responses=responses(401, 403))


@router.get("", response_model=JobList, summary="List training jobs (newest first)",
            responses=responses(422))
def list_jobs(jobs: JobsDep,
                    status: Optional[JobStatus] = Query(None, description="only this status"),
                    product: Optional[str] = Query(None, description="only this product"),
                    limit: int = Query(100, ge=1, le=1000)) -> JobList:
    return JobList(jobs=[Job(**r.public()) for r in jobs.list(status, product)[:limit]])


@router.get("/{job_id}", response_model=Job, summary="A training job's status and progress",
            description="`progress` runs from 0 to 1, `holdout_psnr` is the latest held-out "
                        "PSNR, `eta_s` the estimated seconds left. When `status` is "
                        "`succeeded`, the model is at `/models/{model_id}`.",
            responses=responses(404, 422))
def get_job(job_id: str, jobs: JobsDep) -> Job:
    return Job(**jobs.get(job_id).public())


@router.post("/{job_id}/cancel", response_model=Job, status_code=202,
             summary="Cancel a training job",
             description="A pending job is cancelled at once (200). A running job is asked to "
                         "stop (202, `cancel_requested`); it shows `cancelled` once the worker "
                         "has stopped, and is terminated if it does not stop in time. A job "
                         "that is already over is a 409.",
             responses={200: {"description": "Cancelled", "model": Job},
                        **responses(404, 409, 422)})
def cancel_job(job_id: str, jobs: JobsDep, response: Response) -> Job:
    rec, over = jobs.cancel(job_id)
    if over:
        response.status_code = 200
    return Job(**rec.public())
