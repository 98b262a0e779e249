"""``/v1/jobs``: submit a job (a server path as JSON, or a multipart upload), list your jobs, read one."""
from __future__ import annotations

import json
import logging

from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from egomotion.protocol.jobs import Job, JobCreate, JobList, JobState

from ..context import ServiceContext
from ..deps import Caller, Context, visible_job
from ..errors import ProblemError
from ..job_view import job_model
from ..openapi import problem_responses
from ..security import Principal
from ..store import JobRecord
from .body_limits import MAX_JSON_BODY, limited_request
from .idempotency import IdempotencyKey
from .option_checks import validation_failed
from .path_jobs import path_job
from .upload_form import MAX_FORM_FIELDS, MAX_FORM_FILES, MAX_FORM_PART_BYTES, read_upload_form
from .upload_jobs import upload_job

log = logging.getLogger(__name__)
router = APIRouter(prefix="/v1", tags=["jobs"])


def _accepted(job: JobRecord, created: bool) -> JSONResponse:
    headers = {"Location": f"/v1/jobs/{job.id}"}
    if not created:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(job_model(job).model_dump(mode="json"), status_code=202, headers=headers)


async def _submit_path(request: Request, ctx: ServiceContext, principal: Principal,
                       key: str | None) -> tuple[JobRecord, bool]:
    raw = await limited_request(request, MAX_JSON_BODY, "body", ctx.settings.request_read_timeout_s).body()
    try:
        payload = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ProblemError(400, f"body is not valid JSON: {exc}", field="body", slug="malformed-json") from None
    try:
        body = JobCreate.model_validate(payload)
    except ValidationError as exc:
        raise validation_failed(exc) from None
    return await run_in_threadpool(path_job, ctx, principal, body, key)


async def _submit_upload(request: Request, ctx: ServiceContext, principal: Principal,
                         key: str | None) -> tuple[JobRecord, bool]:
    limited = limited_request(request, ctx.settings.max_upload_bytes, "archive", ctx.settings.request_read_timeout_s)
    async with limited.form(max_files=MAX_FORM_FILES, max_fields=MAX_FORM_FIELDS,
                            max_part_size=MAX_FORM_PART_BYTES) as form:
        upload = read_upload_form(form)
        return await run_in_threadpool(upload_job, ctx, principal, upload.archive, upload.sequence, upload.options,
                                       key)


@router.post("/jobs", status_code=202, response_model=Job, summary="Submit a sequence job",
             responses=problem_responses(400, 403, 404, 408, 409, 413, 415, 422, 429, 503))
async def submit_job(request: Request, ctx: Context, principal: Caller,
                     idempotency_key: IdempotencyKey = None) -> JSONResponse:
    """Either JSON (``JobCreate``: a path under the server's data root) or ``multipart/form-data`` with an
    ``archive`` (zip or tar of a KITTI-layout sequence), optional ``sequence`` and ``options`` (JSON string).
    Answers 202 with the queued job; the same ``Idempotency-Key`` again returns that job."""
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media == "application/json":
        job, created = await _submit_path(request, ctx, principal, idempotency_key)
    elif media == "multipart/form-data":
        job, created = await _submit_upload(request, ctx, principal, idempotency_key)
    else:
        raise ProblemError(415, "send application/json (a path job) or multipart/form-data (an archive)",
                           field="Content-Type", slug="unsupported-media-type")
    if created:
        log.info("job %s queued (%s, sequence %s)", job.id, job.source, job.sequence, extra={"job_id": job.id})
    return _accepted(job, created)


@router.get("/jobs", response_model=JobList, summary="List your jobs", responses=problem_responses(422))
def list_jobs(ctx: Context, principal: Caller,
              state: JobState | None = Query(default=None, description="only jobs in this state"),
              limit: int = Query(default=20, ge=1, le=100), offset: int = Query(default=0, ge=0, le=10**9)) -> JobList:
    """Newest first; an admin key sees everyone's jobs."""
    jobs, total = ctx.store.list(None if principal.admin else principal.owner, state, limit, offset)
    following = offset + len(jobs)
    return JobList(items=[job_model(j) for j in jobs], total=total, limit=limit, offset=offset,
                   next_offset=following if following < total else None)


@router.get("/jobs/{job_id}", response_model=Job, summary="A job's state, progress, timings and error",
            responses=problem_responses(404))
def get_job(job_id: str, ctx: Context, principal: Caller) -> Job:
    return job_model(visible_job(ctx, job_id, principal))
