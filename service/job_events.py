"""Server-sent events of jobs: a ``progress`` event on every change of one, ``done`` once it is final.

The stream of ``GET /v1/jobs/{id}/events`` and of the dashboard's jobs list (several jobs on one connection).
"""
from __future__ import annotations

import time
from typing import AsyncIterator

from fastapi import Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from egomotion.protocol.jobs import TERMINAL_STATES, JobEvent

from .context import ServiceContext
from .job_view import job_event

SSE_FALLBACK_S = 5.0  # a stream wakes on every change made here; this often for changes by other replicas
SSE_KEEPALIVE_S = 15.0
SSE_MAX_S = 3600.0  # a stream ends after an hour; clients reconnect (the SDK does)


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
                event = job_event(job)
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
