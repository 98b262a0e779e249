"""The FastAPI application factory: API routers, problem errors, the store and the executor.

``create_app(settings)`` builds everything from one ``ServiceSettings``; the lifespan recovers interrupted
jobs, then starts the executor, and stops it (jobs back to the queue) on shutdown. The web dashboard
(``service.dashboard``, ``/ui``) and the offline Swagger UI (``/docs``) are part of the same app. Nothing imports
this module but the entry points: routes reach the context through ``service.deps``.
"""
from __future__ import annotations

import logging
import re
import shutil
import time
import uuid
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, AsyncIterator, Callable

from fastapi import FastAPI, Request

from egomotion.logs import log_context
from egomotion.settings.service import ServiceSettings

from .api import health, job_control, job_events, jobs, results
from .context import ServiceContext
from .dashboard import install_dashboard
from .dashboard.live import VehicleMonitor
from .errors import install_problem_handlers
from .executor import JobExecutor
from .metrics import ServiceMetrics
from .models import Check
from .openapi import problem_responses, service_openapi
from .security import KeyRing
from .sessions import SessionStore
from .store import JobStore

log = logging.getLogger(__name__)
API_VERSION = "v1"
_JOB_DIR = re.compile(r"^[0-9a-f]{32}$")


def remove_orphan_job_folders(store: JobStore, results_dir: Path, min_age_s: float) -> list[str]:
    """Folders of uploads whose job was never accepted (the process died between extraction and commit)."""
    removed = []
    now = time.time()
    for folder in results_dir.iterdir():
        if not (folder.is_dir() and _JOB_DIR.match(folder.name)) or now - folder.stat().st_mtime < min_age_s:
            continue
        if store.get(folder.name) is None:
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder.name)
    return removed


HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS"})
_REQUEST_ID = re.compile(r"[A-Za-z0-9._-]{8,64}")
access_log = logging.getLogger("service.access")


def request_id_of(given: str | None) -> str:
    """The client's ``X-Request-ID`` when it is 8-64 safe characters (so it can be followed end to end), else a
    new random one (never a client's arbitrary text in the log)."""
    return given if given and _REQUEST_ID.fullmatch(given) else uuid.uuid4().hex


def create_app(settings: ServiceSettings, extra_checks: dict[str, Callable[[], Check]] | None = None,
               on_shutdown: Callable[[], None] | None = None, zenoh_session: Any = None) -> FastAPI:
    """The service as an ASGI app (one process: it holds the executor). ``extra_checks`` join ``/readyz`` and
    ``on_shutdown`` runs after the executor stopped (``egomotion serve``: its stream worker and router);
    ``zenoh_session`` (``egomotion serve``'s) feeds the dashboard's live vehicles panel."""
    results_dir = settings.resolved_results_dir
    results_dir.mkdir(parents=True, exist_ok=True)
    settings.state_dir.mkdir(parents=True, exist_ok=True)
    store = JobStore(settings.resolved_database_url)
    metrics = ServiceMetrics(store.count_by_state)
    keys = KeyRing(settings.keys())
    if not len(keys):
        log.warning("no API keys configured (EGOMOTION_API_KEYS): every authenticated request will get 401")
    context = ServiceContext(settings, store, JobExecutor(store, settings, metrics), metrics, keys,
                             dict(extra_checks or {}), SessionStore(store.engine, settings.session_ttl_s))
    store.on_change = context.changes.changed

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        # A SQLite store belongs to this process alone: whatever it left running was interrupted.
        recovered = store.recover(all_running=store.is_sqlite, lease_s=settings.job_lease_s,
                                  max_attempts=settings.max_attempts)
        if recovered:
            log.warning("%d interrupted job(s) queued again: %s", len(recovered), ", ".join(recovered))
        # With a shared database another replica may be mid-upload: only folders older than an hour go then.
        orphans = remove_orphan_job_folders(store, results_dir, 0.0 if store.is_sqlite else 3600.0)
        if orphans:
            log.info("removed %d folder(s) of uploads that were never accepted", len(orphans))
        context.executor.start()
        if zenoh_session is not None:
            context.live = VehicleMonitor(zenoh_session).start()
        try:
            yield
        finally:
            if context.live is not None:
                context.live.close()  # before on_shutdown closes the session
            context.executor.stop()
            store.close()
            if on_shutdown is not None:
                on_shutdown()

    app = FastAPI(
        title="hybrid-egomotion batch service", version="1.0.0", lifespan=lifespan, docs_url=None, redoc_url=None,
        description="Stereo egomotion jobs on KITTI-layout sequences: submit, follow, fetch poses, masks and "
                    "metrics. Authenticate with `Authorization: Bearer <API key>`; errors are RFC 9457 problems.",
        responses=problem_responses(401),
    )
    app.state.service = context
    install_problem_handlers(app)
    app.include_router(health.router)
    app.include_router(jobs.router)
    app.include_router(job_events.router)
    app.include_router(job_control.router)
    app.include_router(results.router)
    install_dashboard(app)
    app.openapi = lambda: service_openapi(app)  # type: ignore[method-assign]

    @app.middleware("http")
    async def _observe(request: Request, call_next):
        """Every request: an id (the client's ``X-Request-ID`` if it is a sane one, else a new one) on every log
        line it causes and on the answer, one access-log line, and its latency by method, route and status."""
        request_id = request_id_of(request.headers.get("x-request-id"))
        started = time.perf_counter()
        status = 500
        with log_context(request_id=request_id):
            try:
                response = await call_next(request)
                status = response.status_code
                response.headers["X-Request-ID"] = request_id
                return response
            finally:
                elapsed = time.perf_counter() - started
                route = getattr(request.scope.get("route"), "path", "unmatched")
                method = request.method if request.method in HTTP_METHODS else "other"  # no series per made-up verb
                metrics.http_latency.labels(method, route, str(status)).observe(elapsed)
                access_log.info("%s %s %d %.1f ms", method, route, status, elapsed * 1e3)

    return app
