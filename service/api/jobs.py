"""``/v1/jobs``: submit (upload or server path), list, inspect, follow (SSE) and cancel jobs."""
from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import re
import shutil
import time
import uuid
from pathlib import Path
from typing import Annotated, Any, AsyncIterator

from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response, StreamingResponse
from pydantic import ValidationError
from starlette.datastructures import UploadFile

from ..app import ServiceContext
from ..errors import ProblemError, hide_paths, validation_problem
from ..models import SEQUENCE_PATTERN, TERMINAL_STATES, Job, JobCreate, JobEvent, JobList, JobOptions, JobState, Problem
from ..runner import job_paths, remove_job_files, resolve_checkpoint
from ..security import Principal, require_principal
from ..store import IdempotencyConflict, JobRecord
from ..uploads import ExtractLimits, UploadError, extract_archive, locate_dataset
from .common import context, job_model, visible_job

log = logging.getLogger(__name__)
router = APIRouter(prefix="/v1", tags=["jobs"])

MAX_JSON_BODY = 1024 * 1024
_DRAIN_EXTRA = 64 * 1024 * 1024  # past the limit, read (and drop) this much so the client sees the 413
_PROBLEMS: dict[int | str, dict[str, Any]] = {
    code: {"model": Problem, "content": {"application/problem+json": {}}}
    for code in (400, 403, 404, 409, 413, 415, 422, 503)
}
IdempotencyKey = Annotated[str | None, Header(alias="Idempotency-Key", min_length=1, max_length=255,
                                              pattern=r"^[\x21-\x7e]+$",
                                              description="retrying with the same key returns the same job")]


# ---- request bodies ----------------------------------------------------------------------------------
def _too_large(limit: int, field: str, close: bool = False) -> ProblemError:
    return ProblemError(413, f"request body is larger than the limit of {limit} bytes", field=field,
                        slug="upload-too-large", limit_bytes=limit, headers={"Connection": "close"} if close else None)


def limited_request(request: Request, limit: int, field: str, read_timeout_s: float) -> Request:
    """The request with its body counted: past ``limit`` bytes it answers 413 naming ``field``; a body that stalls
    for ``read_timeout_s`` between chunks is a 408.

    A declared ``Content-Length`` past the limit by more than what is drained for the client's sake is refused
    at once, nothing read, and the connection closed: a client announcing 10^11 bytes is not waited for."""
    declared = request.headers.get("content-length", "")
    over = declared.isdigit() and int(declared) > limit
    if over and int(declared) > limit + _DRAIN_EXTRA:
        raise _too_large(limit, field, close=True)
    received = 0

    async def next_message():
        try:
            return await asyncio.wait_for(request.receive(), read_timeout_s)
        except asyncio.TimeoutError:
            raise ProblemError(408, f"the request body stalled: nothing received for {read_timeout_s:g} s "
                                    f"(request_read_timeout_s)", field=field, slug="request-timeout",
                               headers={"Connection": "close"}) from None

    async def drain_then_refuse() -> None:
        drained = 0
        while drained < _DRAIN_EXTRA:
            message = await next_message()
            drained += len(message.get("body", b""))
            if message["type"] != "http.request" or not message.get("more_body", False):
                break
        raise _too_large(limit, field)

    async def receive():
        nonlocal received
        if over:
            await drain_then_refuse()
        message = await next_message()
        if message["type"] == "http.request":
            received += len(message.get("body", b""))
            if received > limit:
                if message.get("more_body", False):
                    await drain_then_refuse()
                raise _too_large(limit, field)
        return message

    return Request(request.scope, receive)


class _Invalid(Exception):
    """Pydantic errors of a body part, answered as one 422 problem listing them."""

    def __init__(self, errors: list[dict[str, Any]]) -> None:
        self.errors = errors


def _options(raw: Any, prefix: tuple = ("options",)) -> JobOptions:
    try:
        return JobOptions.model_validate(raw if raw is not None else {})
    except ValidationError as exc:
        raise _Invalid([{**e, "loc": ("body", *prefix, *e["loc"])} for e in exc.errors()]) from None


def _check_options(options: JobOptions, settings) -> None:
    """The CLI's rules that the model cannot express (parse_size, checkpoint lookup)."""
    from egomotion.estimator_options import parse_size

    try:
        parse_size(options.size)
    except ValueError as exc:
        raise ProblemError(422, str(exc), field="options.size", slug="validation") from None
    try:
        resolve_checkpoint(options.checkpoint, settings)
    except ValueError as exc:
        raise ProblemError(422, str(exc), field="options.checkpoint", slug="validation") from None
    if options.task == "adapt":
        if settings.models_dir is None:
            raise ProblemError(422, "this server has no models folder (EGOMOTION_MODELS_DIR): an adaptation has "
                               "nowhere to write its model", field="options.task", slug="validation")
        if options.model_name and (settings.models_dir / options.model_name).exists():
            raise ProblemError(422, f"a model named {options.model_name!r} exists already", field="options.model_name",
                               slug="validation")


def _request_hash(*parts: Any) -> str:
    digest = hashlib.sha256()
    for part in parts:
        digest.update(part if isinstance(part, bytes) else json.dumps(part, sort_keys=True).encode())
        digest.update(b"\x00")
    return digest.hexdigest()


def _replayed(ctx, principal: Principal, key: str | None, request_hash: str) -> JobRecord | None:
    if key is None:
        return None
    existing = ctx.store.find_idempotent(principal.owner, key)
    if existing is not None and existing.request_hash != request_hash:
        raise ProblemError(422, "this Idempotency-Key was used for a different request", field="Idempotency-Key",
                           slug="idempotency-key-reused", job_id=existing.id)
    return existing


def _open_sequence(settings, root: Path, sequence: str, field: str, confine_to: Path,
                   shown: dict[Path, str] | None = None):
    """Open and validate a sequence, every file confined to ``confine_to``; a 422 naming ``field`` if it is not
    usable, a 403 if a file links out of its folder (server paths hidden in both)."""
    from egomotion.data.kitti import OutsideRootError, open_kitti_sequence
    from egomotion.images import FrameTooLargeError

    try:
        return open_kitti_sequence(root, sequence, confine_to=confine_to, max_pixels=settings.max_frame_pixels)
    except FrameTooLargeError as exc:
        raise ProblemError(422, hide_paths(str(exc), settings, shown), field=field, slug="frame-too-large") \
            from None
    except OutsideRootError as exc:
        raise ProblemError(403, f"sequence {sequence!r}: {hide_paths(str(exc), settings, shown)}", field=field,
                           slug="path-outside-data-root") from None
    except (ValueError, OSError) as exc:
        message = hide_paths(str(exc), settings, shown)
        raise ProblemError(422, f"not a usable KITTI sequence: {message}", field=field, slug="invalid-sequence") \
            from None


def _insert(ctx, record: JobRecord, cleanup: Path | None) -> tuple[JobRecord, bool]:
    if ctx.store.count_queued() >= ctx.settings.max_queued:
        if cleanup is not None:
            shutil.rmtree(cleanup, ignore_errors=True)
        raise ProblemError(503, f"the queue is full ({ctx.settings.max_queued} jobs waiting); retry later",
                           slug="queue-full", headers={"Retry-After": "30"})
    active = ctx.store.count_active(record.owner)
    if active >= ctx.settings.max_active_per_user:  # one user's quota: the queue stays open to the others
        if cleanup is not None:
            shutil.rmtree(cleanup, ignore_errors=True)
        raise ProblemError(429, f"you have {active} jobs queued or running, the most one user may have "
                                f"(max_active_per_user); retry when one has finished", slug="quota-exceeded",
                           headers={"Retry-After": "30"})
    try:
        job, created = ctx.store.create(record)
    except IdempotencyConflict as exc:
        if cleanup is not None:
            shutil.rmtree(cleanup, ignore_errors=True)
        raise ProblemError(422, "this Idempotency-Key was used for a different request", field="Idempotency-Key",
                           slug="idempotency-key-reused", job_id=exc.existing.id) from None
    if not created and cleanup is not None:  # lost a race with the same retried request
        shutil.rmtree(cleanup, ignore_errors=True)
    if created:
        ctx.metrics.jobs_submitted.labels(record.source).inc()
        ctx.executor.wake()
    return job, created


def _record(principal: Principal, job_id: str, source: str, sequence: str, data_path: Path, options: JobOptions,
            frames: int, key: str | None, request_hash: str) -> JobRecord:
    usable = frames if options.max_frames is None else min(frames, options.max_frames)
    return JobRecord(id=job_id, owner=principal.owner, state="queued", source=source, sequence=sequence,
                     data_path=str(data_path), options=options.model_dump(mode="json"), frames_total=usable - 1,
                     frames_done=0, attempts=0, restarted=False, cancel_requested=False,
                     idempotency_key=key, request_hash=request_hash)


def _path_job(ctx, principal: Principal, body: JobCreate, key: str | None) -> tuple[JobRecord, bool]:
    settings = ctx.settings
    request_hash = _request_hash("path", body.model_dump(mode="json"))
    existing = _replayed(ctx, principal, key, request_hash)
    if existing is not None:
        return existing, False
    if settings.data_root is None:
        raise ProblemError(422, "this server has no data root (EGOMOTION_DATA_ROOT): upload an archive instead",
                           field="path", slug="path-jobs-disabled")
    _check_options(body.options, settings)
    root = settings.data_root.resolve()
    if "\x00" in body.path:
        raise ProblemError(422, "path has a NUL character", field="path", slug="validation")
    given = Path(body.path)
    candidate = (given if given.is_absolute() else root / given).resolve()
    if not candidate.is_relative_to(root):
        raise ProblemError(403, f"path {body.path!r} is outside the server's data root", field="path",
                           slug="path-outside-data-root")
    if not candidate.is_dir():
        raise ProblemError(422, f"path {body.path!r} is not a folder under the data root", field="path",
                           slug="path-not-found")
    if not (candidate / "sequences" / body.sequence).is_dir():
        seqs = candidate / "sequences"
        found = sorted(p.name for p in seqs.iterdir() if p.is_dir() and not p.name.startswith(".")) \
            if seqs.is_dir() else []
        has = f"it has {', '.join(found)}" if found else "it has no sequences/ folder with a sequence in it"
        raise ProblemError(422, f"no sequence {body.sequence!r} under {body.path!r}/sequences ({has})",
                           field="sequence", slug="sequence-not-found")
    sequence = _open_sequence(settings, candidate, body.sequence, "path", confine_to=root)
    record = _record(principal, uuid.uuid4().hex, "path", body.sequence, candidate, body.options, len(sequence),
                     key, request_hash)
    return _insert(ctx, record, None)


def _upload_job(ctx, principal: Principal, archive: UploadFile, sequence: str | None, options: JobOptions,
                key: str | None) -> tuple[JobRecord, bool]:
    settings = ctx.settings
    digest = hashlib.sha256()
    archive.file.seek(0)
    while chunk := archive.file.read(1024 * 1024):
        digest.update(chunk)
    request_hash = _request_hash("upload", digest.hexdigest(), sequence, options.model_dump(mode="json"))
    existing = _replayed(ctx, principal, key, request_hash)
    if existing is not None:
        return existing, False
    _check_options(options, settings)
    job_id = uuid.uuid4().hex
    paths = job_paths(settings, job_id)
    paths.root.mkdir(parents=True)
    try:
        stored = paths.root / "upload.archive"
        archive.file.seek(0)
        with open(stored, "wb") as out:
            shutil.copyfileobj(archive.file, out, 1024 * 1024)
        limits = ExtractLimits(settings.max_extracted_bytes, settings.max_archive_members,
                               settings.max_compression_ratio)
        extract_archive(stored, paths.input, limits)
        stored.unlink()
        dataset, name = locate_dataset(paths.input, sequence)
        opened = _open_sequence(settings, dataset, name, "archive", confine_to=paths.root,
                                shown={paths.input: "<archive>"})
        record = _record(principal, job_id, "upload", name, dataset, options, len(opened), key, request_hash)
    except UploadError as exc:
        shutil.rmtree(paths.root, ignore_errors=True)
        raise ProblemError(exc.status, exc.detail, field=exc.field, slug=exc.slug) from None
    except BaseException:
        shutil.rmtree(paths.root, ignore_errors=True)
        raise
    return _insert(ctx, record, paths.root)


def _accepted(job: JobRecord, created: bool) -> JSONResponse:
    headers = {"Location": f"/v1/jobs/{job.id}"}
    if not created:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(job_model(job).model_dump(mode="json"), status_code=202, headers=headers)


# ---- routes --------------------------------------------------------------------------------------------
@router.post("/jobs", status_code=202, response_model=Job, summary="Submit a sequence job",
             responses=_PROBLEMS)
async def submit_job(request: Request, principal: Principal = Depends(require_principal),
                     idempotency_key: IdempotencyKey = None) -> JSONResponse:
    """Either JSON (``JobCreate``: a path under the server's data root) or ``multipart/form-data`` with an
    ``archive`` (zip or tar of a KITTI-layout sequence), optional ``sequence`` and ``options`` (JSON string).
    Answers 202 with the queued job; the same ``Idempotency-Key`` again returns that job."""
    ctx = context(request)
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    try:
        if media == "application/json":
            raw = await limited_request(request, MAX_JSON_BODY, "body", ctx.settings.request_read_timeout_s).body()
            try:
                payload = json.loads(raw)
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise ProblemError(400, f"body is not valid JSON: {exc}", field="body", slug="malformed-json") \
                    from None
            try:
                body = JobCreate.model_validate(payload)
            except ValidationError as exc:
                raise _Invalid([{**e, "loc": ("body", *e["loc"])} for e in exc.errors()]) from None
            job, created = await run_in_threadpool(_path_job, ctx, principal, body, idempotency_key)
        elif media == "multipart/form-data":
            limited = limited_request(request, ctx.settings.max_upload_bytes, "archive",
                                      ctx.settings.request_read_timeout_s)
            async with limited.form(max_files=1, max_fields=4, max_part_size=256 * 1024) as form:
                archive = form.get("archive")
                if not isinstance(archive, UploadFile):
                    raise ProblemError(422, "multipart body needs a file part named 'archive'", field="archive",
                                       slug="validation")
                unknown = sorted(set(form.keys()) - {"archive", "sequence", "options"})
                if unknown:
                    raise ProblemError(422, f"unknown form field {unknown[0]!r}", field=unknown[0],
                                       slug="validation")
                sequence = form.get("sequence")
                if sequence is not None and not isinstance(sequence, str):
                    raise ProblemError(422, "sequence must be a text field", field="sequence", slug="validation")
                sequence = (sequence or "").strip() or None
                if sequence is not None and not re.fullmatch(SEQUENCE_PATTERN, sequence):
                    raise ProblemError(422, f"sequence {sequence!r} must match {SEQUENCE_PATTERN}",
                                       field="sequence", slug="validation")
                options_text = form.get("options")
                if options_text is not None and not isinstance(options_text, str):
                    raise ProblemError(422, "options must be a text field (JSON)", field="options",
                                       slug="validation")
                try:
                    options_raw = json.loads(options_text) if options_text and options_text.strip() else {}
                except json.JSONDecodeError as exc:
                    raise ProblemError(422, f"options is not valid JSON: {exc}", field="options",
                                       slug="validation") from None
                options = _options(options_raw)
                job, created = await run_in_threadpool(_upload_job, ctx, principal, archive, sequence, options,
                                                       idempotency_key)
        else:
            raise ProblemError(415, "send application/json (a path job) or multipart/form-data (an archive)",
                               field="Content-Type", slug="unsupported-media-type")
    except _Invalid as invalid:
        return validation_problem(request, invalid.errors)
    if created:
        log.info("job %s queued (%s, sequence %s)", job.id, job.source, job.sequence, extra={"job_id": job.id})
    return _accepted(job, created)


@router.get("/jobs", response_model=JobList, summary="List your jobs", responses=_PROBLEMS)
def list_jobs(request: Request, principal: Principal = Depends(require_principal),
              state: JobState | None = Query(default=None, description="only jobs in this state"),
              limit: int = Query(default=20, ge=1, le=100), offset: int = Query(default=0, ge=0, le=10**9)) -> JobList:
    """Newest first; an admin key sees everyone's jobs."""
    ctx = context(request)
    jobs, total = ctx.store.list(None if principal.admin else principal.owner, state, limit, offset)
    following = offset + len(jobs)
    return JobList(items=[job_model(j) for j in jobs], total=total, limit=limit, offset=offset,
                   next_offset=following if following < total else None)


@router.get("/jobs/{job_id}", response_model=Job, summary="A job's state, progress, timings and error",
            responses=_PROBLEMS)
def get_job(job_id: str, request: Request, principal: Principal = Depends(require_principal)) -> Job:
    return job_model(visible_job(context(request), job_id, principal))


def _event(job: JobRecord) -> JobEvent:
    return JobEvent(id=job.id, state=job.state, frames_done=job.frames_done, frames_total=job.frames_total,
                    error=job.error)


SSE_FALLBACK_S = 5.0  # a stream wakes on every change made here; this often for changes by other replicas
SSE_KEEPALIVE_S = 15.0
SSE_MAX_S = 3600.0  # a stream ends after an hour; clients reconnect (the SDK does)


@router.get("/jobs/{job_id}/events", summary="Server-sent progress events",
            responses={200: {"content": {"text/event-stream": {}},
                             "description": "`progress` events, then one `done` event in a final state"},
                       **_PROBLEMS})
async def job_events(job_id: str, request: Request,
                     principal: Principal = Depends(require_principal)) -> StreamingResponse:
    """One ``progress`` event (data: ``JobEvent`` JSON) on every change, ``done`` when the job is final."""
    ctx = context(request)
    await run_in_threadpool(visible_job, ctx, job_id, principal)
    return event_stream_response(job_event_stream(ctx, request, [job_id]))


async def job_event_stream(ctx: ServiceContext, request: Request, job_ids: list[str]) -> AsyncIterator[str]:
    """Server-sent events of some jobs (already checked visible): a ``progress`` event (data: ``JobEvent``) on
    every change of one, its ``done`` event once it is final; the stream ends when all are final (or gone)."""
    last: dict[str, JobEvent] = {}
    watching = list(dict.fromkeys(job_ids))
    count = 0
    opened = last_sent = time.monotonic()
    # registered before the first read: a change between a read and the wait wakes the wait at once
    with ctx.changes.watch(watching) as changes:
        while watching and time.monotonic() - opened < SSE_MAX_S:
            for job_id in list(watching):
                job = await run_in_threadpool(ctx.store.get, job_id)
                if job is None:  # purged meanwhile
                    watching.remove(job_id)
                    continue
                event = _event(job)
                final = job.state in TERMINAL_STATES
                if event != last.get(job_id) or final:
                    count += 1
                    name = "done" if final else "progress"
                    yield f"id: {count}\nevent: {name}\ndata: {event.model_dump_json()}\n\n"
                    last[job_id], last_sent = event, time.monotonic()
                if final:
                    watching.remove(job_id)
            if not watching:
                return
            if time.monotonic() - last_sent > SSE_KEEPALIVE_S:
                yield ": keep-alive\n\n"
                last_sent = time.monotonic()
            if await request.is_disconnected():
                return
            await changes.wait_for(SSE_FALLBACK_S)


def event_stream_response(events: AsyncIterator[str]) -> StreamingResponse:
    """Server-sent events, unbuffered by proxies."""
    return StreamingResponse(events, media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@router.delete("/jobs/{job_id}", response_model=Job, status_code=202, summary="Cancel a job, or purge a finished one",
               responses={200: {"model": Job, "description": "already cancelled"},
                          204: {"description": "purged: the job and its files are gone"}, **_PROBLEMS})
def cancel_job(job_id: str, request: Request, principal: Principal = Depends(require_principal),
               purge: Annotated[bool, Query(description="delete a finished job with its inputs and results "
                                                        "instead of cancelling")] = False) -> Response:
    """A queued job is cancelled at once; a running one stops at its next frame (202, then ``cancelled``).
    ``?purge=true`` deletes a finished (succeeded, failed or cancelled) job, its record and files (204); a job
    still queued or running is cancelled first, then purged once it has stopped (409 until then)."""
    ctx = context(request)
    job = visible_job(ctx, job_id, principal)
    if purge:
        return _purge(ctx, job)
    if job.state in ("succeeded", "failed"):
        raise ProblemError(409, f"job {job_id} already {job.state}; nothing to cancel (?purge=true deletes it)",
                           field="job_id", slug="job-finished", state=job.state)
    if job.state == "cancelled":
        return JSONResponse(job_model(job).model_dump(mode="json"), status_code=200)
    updated = ctx.store.request_cancel(job_id)
    ctx.executor.cancel(job_id)
    log.info("job %s cancel requested", job_id, extra={"job_id": job_id})
    return JSONResponse(job_model(updated or job).model_dump(mode="json"), status_code=202)


def _purge(ctx: ServiceContext, job: JobRecord) -> Response:
    """The record first (the API then answers 404 for the job), then the folder: as the retention does."""
    if job.state not in TERMINAL_STATES:
        raise ProblemError(409, f"job {job.id} is {job.state}: cancel it first, then purge it once it has stopped",
                           field="job_id", slug="job-not-finished", state=job.state)
    if not ctx.store.delete_finished(job.id):  # deleted meanwhile (retention, another replica, a second purge)
        raise ProblemError(404, f"no job {job.id!r}", field="job_id", slug="job-not-found")
    remove_job_files(ctx.settings, job.id)
    log.info("job %s purged", job.id, extra={"job_id": job.id})
    return Response(status_code=204)
