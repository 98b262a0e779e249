"""``DELETE /v1/jobs/{id}``: cancel a job, or (``?purge=true``) delete a finished one with its files."""
from __future__ import annotations

import logging
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse, Response

from egomotion.protocol.jobs import TERMINAL_STATES, Job

from ..context import ServiceContext
from ..deps import Caller, Context, visible_job
from ..errors import ProblemError
from ..job_view import job_model
from ..openapi import problem_responses
from ..runner import remove_job_files
from ..store import JobRecord

log = logging.getLogger(__name__)
router = APIRouter(prefix="/v1", tags=["jobs"])


def purge_job(ctx: ServiceContext, job: JobRecord) -> Response:
    """The record first (the API then answers 404 for the job), then the folder: as the retention does."""
    if job.state not in TERMINAL_STATES:
        raise ProblemError(409, f"job {job.id} is {job.state}: cancel it first, then purge it once it has stopped",
                           field="job_id", slug="job-not-finished", state=job.state)
    if not ctx.store.delete_finished(job.id):  # deleted meanwhile (retention, another replica, a second purge)
        raise ProblemError(404, f"no job {job.id!r}", field="job_id", slug="job-not-found")
    remove_job_files(ctx.settings, job.id)
    log.info("job %s purged", job.id, extra={"job_id": job.id})
    return Response(status_code=204)


def request_cancel(ctx: ServiceContext, job: JobRecord) -> JSONResponse:
    """A queued job is cancelled at once, a running one at its next frame (202); 200 if it was already."""
    if job.state in ("succeeded", "failed"):
        raise ProblemError(409, f"job {job.id} already {job.state}; nothing to cancel (?purge=true deletes it)",
                           field="job_id", slug="job-finished", state=job.state)
    if job.state == "cancelled":
        return JSONResponse(job_model(job).model_dump(mode="json"), status_code=200)
    updated = ctx.store.request_cancel(job.id)
    ctx.executor.cancel(job.id)
    log.info("job %s cancel requested", job.id, extra={"job_id": job.id})
    return JSONResponse(job_model(updated or job).model_dump(mode="json"), status_code=202)


@router.delete("/jobs/{job_id}", response_model=Job, status_code=202, summary="Cancel a job, or purge a finished one",
               responses={200: {"model": Job, "description": "already cancelled"},
                          204: {"description": "purged: the job and its files are gone"},
                          **problem_responses(403, 404, 409)})
def cancel_job(job_id: str, ctx: Context, principal: Caller,
               purge: Annotated[bool, Query(description="delete a finished job with its inputs and results "
                                                        "instead of cancelling")] = False) -> Response:
    """A queued job is cancelled at once; a running one stops at its next frame (202, then ``cancelled``).
    ``?purge=true`` deletes a finished (succeeded, failed or cancelled) job, its record and files (204); a job
    still queued or running is cancelled first, then purged once it has stopped (409 until then)."""
    job = visible_job(ctx, job_id, principal)
    return purge_job(ctx, job) if purge else request_cancel(ctx, job)
