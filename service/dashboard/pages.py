"""The dashboard's pages: jobs list, new job, job page, and the few views only a browser needs.

Every page needs a session (:func:`page_session`) and reads the jobs through the API's own ``visible_job`` and
``JobStore.list``, so a user sees only their jobs and an admin sees all. Everything a page changes goes through
``/v1`` from the page's script (cookie + ``X-CSRF-Token``), so the API's validation answers every form.
"""
from __future__ import annotations

import re
from urllib.parse import urlencode

from fastapi import APIRouter, Depends, Path as PathParam, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response

from egomotion.evaluation.plots import DEPTH_VIEW_MAX_M, depth_colour_table
from egomotion.protocol.jobs import JobOptions, JobState

from ..deps import JOB_ID_PATTERN, service_context as context, visible_job
from ..errors import ProblemError
from ..job_events import event_stream_response, job_event_stream
from ..job_view import job_model
from ..runner import job_paths
from ..sessions import Session
from .auth import page_session
from .render import SECURITY_HEADERS, render
from .views import job_so_far, metric_rows, read_metrics, server_inputs, server_sequences, shown_frames

router = APIRouter(include_in_schema=False)
PAGE_SIZE = 20
STATES = ("queued", "running", "succeeded", "failed", "cancelled")
_JOB_ID = re.compile(JOB_ID_PATTERN)


@router.get("/")
@router.get("/ui")
@router.get("/ui/")
def home() -> RedirectResponse:
    return RedirectResponse("/ui/jobs", status_code=303)


def _page(request: Request, session: Session, template: str, active: str, values: dict,
          status_code: int = 200) -> Response:
    ctx = context(request)
    return render(request, template, {"session": session, "active": active,
                                      "live_available": ctx.live is not None, **values}, status_code)


@router.get("/ui/jobs")
def jobs_page(request: Request, session: Session = Depends(page_session),
              state: JobState | None = Query(default=None), offset: int = Query(default=0, ge=0, le=10**9),
              limit: int = Query(default=PAGE_SIZE, ge=1, le=100)) -> Response:
    ctx = context(request)
    principal = session.principal
    jobs, total = ctx.store.list(None if principal.admin else principal.owner, state, limit, offset)
    rows = [{"job": job_model(j), "t_rel": (read_metrics(ctx.settings, j) or {}).get("t_rel_percent")}
            for j in jobs]

    def page_url(at: int) -> str:
        query = {"offset": at, **({"state": state} if state else {}), **({"limit": limit} if limit != PAGE_SIZE else {})}
        return "/ui/jobs?" + urlencode(query)

    return _page(request, session, "jobs.html", "jobs", {
        "rows": rows, "total": total, "state": state, "states": STATES, "offset": offset,
        "first": offset + 1 if rows else 0, "last": offset + len(rows),
        "previous_url": page_url(max(offset - limit, 0)) if offset > 0 else None,
        "next_url": page_url(offset + limit) if offset + len(rows) < total else None,
    })


@router.get("/ui/jobs/events")
async def jobs_events(request: Request, session: Session = Depends(page_session),
                      ids: str = Query(max_length=33 * PAGE_SIZE * 5)) -> Response:
    """Server-sent events of several jobs at once (the jobs list: one connection, not one per row)."""
    ctx = context(request)
    wanted = [i for i in ids.split(",") if _JOB_ID.match(i)][:PAGE_SIZE * 5]

    def visible() -> list[str]:
        return [i for i in wanted if (job := ctx.store.get(i)) is not None and session.principal.may_see(job.owner)]

    return event_stream_response(job_event_stream(ctx, request, await run_in_threadpool(visible)))


@router.get("/ui/jobs/new")
def new_job_page(request: Request, session: Session = Depends(page_session)) -> Response:
    ctx = context(request)
    defaults = JobOptions()
    sequences = server_sequences(ctx.settings.data_root) + server_inputs(ctx.settings.data_root)
    return _page(request, session, "new_job.html", "new", {
        "sequences": sequences, "usable": [s for s in sequences if not s["unusable"]],
        "has_data_root": ctx.settings.data_root is not None,
        "defaults": defaults, "max_upload_mib": ctx.settings.max_upload_bytes // (1024 * 1024),
    })


@router.get("/ui/jobs/{job_id}")
def job_page(request: Request, job_id: str, session: Session = Depends(page_session)) -> Response:
    ctx = context(request)
    try:
        record = visible_job(ctx, job_id, session.principal)
    except ProblemError as exc:
        return _page(request, session, "not_found.html", "jobs", {"detail": exc.detail}, status_code=404)
    job = job_model(record)
    metrics = read_metrics(ctx.settings, record)
    colours = depth_colour_table()  # the legend is drawn from the same table as the images
    gradient = ", ".join(f"rgb({r}, {g}, {b})" for r, g, b in [*colours[::32].tolist(), colours[-1].tolist()])
    return _page(request, session, "job.html", "jobs", {
        "job": job, "metrics": metric_rows(metrics),
        "has_metrics": metrics is not None, "frames": shown_frames(ctx.settings, record),
        "depth_gradient": gradient, "depth_max_m": DEPTH_VIEW_MAX_M,
    })


@router.get("/ui/jobs/{job_id}/frames")
def job_frames(request: Request, job_id: str, session: Session = Depends(page_session),
               since: int = Query(default=0, ge=0, le=10**9), motions: bool = True,
               truth: bool = False) -> JSONResponse:
    """The job's progress, the frames whose mask and depth are saved, its motions and positions so far (a running
    job's grow as it goes) and its ground truth's, in one snapshot: see :func:`job_so_far`."""
    ctx = context(request)
    record = visible_job(ctx, job_id, session.principal)
    return JSONResponse(job_so_far(ctx.settings, record, since, motions, truth), headers={"Cache-Control": "no-store"})


@router.get("/ui/jobs/{job_id}/depth/{frame}.png")
def depth_view(request: Request, job_id: str, frame: int = PathParam(ge=0, le=10**9),
               session: Session = Depends(page_session)) -> FileResponse:
    """Frame ``frame``'s depth, colour-mapped (0 m red to ``DEPTH_VIEW_MAX_M`` blue, invalid black)."""
    ctx = context(request)
    record = visible_job(ctx, job_id, session.principal)
    frames = job_paths(ctx.settings, record.id).frames
    if not frames.mask_path(frame).is_file():
        raise ProblemError(404, f"job {record.id} has no frame {frame}", field="frame", slug="frame-not-found")
    return FileResponse(frames.depth_view(frame), media_type="image/png",
                        headers={"X-Content-Type-Options": SECURITY_HEADERS["X-Content-Type-Options"]})
