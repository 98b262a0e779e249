"""``GET /v1/jobs/{id}/events``: a job's progress as server-sent events (``service.job_events``)."""
from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from ..deps import Caller, Context, visible_job
from ..job_events import event_stream_response, job_event_stream
from ..openapi import problem_responses

router = APIRouter(prefix="/v1", tags=["jobs"])


@router.get("/jobs/{job_id}/events", summary="Server-sent progress events",
            responses={200: {"content": {"text/event-stream": {}},
                             "description": "`progress` events, then one `done` event in a final state"},
                       **problem_responses(404)})
async def job_events(job_id: str, request: Request, ctx: Context, principal: Caller) -> StreamingResponse:
    """One ``progress`` event (data: ``JobEvent`` JSON) on every change, ``done`` when the job is final."""
    await run_in_threadpool(visible_job, ctx, job_id, principal)
    return event_stream_response(job_event_stream(ctx, request, [job_id]))
