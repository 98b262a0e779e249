"""Liveness, readiness (database, executor, model, results folder) and Prometheus metrics."""
from __future__ import annotations

import os
import threading
import time

from fastapi import APIRouter, Depends, Request
from fastapi.security import HTTPAuthorizationCredentials
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from ..models import Check, Health, Readiness
from ..deps import service_context
from ..errors import ProblemError
from ..security import bearer_scheme

router = APIRouter(tags=["health"])
_MODEL_CHECK_TTL_S = 300.0
_model_check: dict[str, object] = {}
_model_lock = threading.Lock()


def _model_loadable() -> Check:
    """Can the default front end be built? Cached: building it is not free."""
    with _model_lock:
        cached = _model_check.get("result")
        if cached is not None and time.monotonic() - float(_model_check["at"]) < _MODEL_CHECK_TTL_S:  # type: ignore[arg-type]
            return cached  # type: ignore[return-value]
        try:
            from egomotion.frontends import make_frontend

            frontend = make_frontend("classical")
            result = Check(ok=True, reason=f"classical front end ({frontend.model_id})")
        except Exception as exc:  # anything: the point is to say what is wrong
            result = Check(ok=False, reason=f"classical front end cannot be built: {type(exc).__name__}: {exc}")
        _model_check.update(result=result, at=time.monotonic())
        return result


def _has_key(ctx, request: Request) -> bool:
    """Whether the request carries a configured API key (``Authorization: Bearer``)."""
    try:
        ctx.keys.authenticate(request.headers.get("authorization"))
    except ProblemError:
        return False
    return True


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
def healthz() -> Health:
    return Health()


@router.get("/readyz", response_model=Readiness, summary="Readiness, with a reason for each failed check",
            responses={503: {"model": Readiness, "description": "not ready"}})
def readyz(request: Request) -> JSONResponse:
    ctx = service_context(request)
    checks: dict[str, Check] = {}
    try:
        ctx.store.ping()
        checks["database"] = Check(ok=True)
    except Exception as exc:
        checks["database"] = Check(ok=False, reason=f"database unreachable: {type(exc).__name__}: {exc}")
    ok, reason = ctx.executor.ready()
    checks["executor"] = Check(ok=ok, reason=reason or f"{ctx.settings.executor}, concurrency "
                                                        f"{ctx.settings.concurrency}")
    checks["model"] = _model_loadable()
    results = ctx.settings.resolved_results_dir
    writable = results.is_dir() and os.access(results, os.W_OK)
    checks["results_dir"] = Check(ok=writable, reason=None if writable else "results folder is not writable")
    for name, check in ctx.extra_checks.items():
        try:
            checks[name] = check()
        except Exception as exc:
            checks[name] = Check(ok=False, reason=f"{type(exc).__name__}: {exc}")
    ready = all(c.ok for c in checks.values())
    if not _has_key(ctx, request):  # anyone may probe readiness; only key holders see why a check fails
        checks = {name: c if c.ok else Check(ok=False, reason=f"{name} check failed (its reason is shown to "
                                                                f"callers with an API key)")
                  for name, c in checks.items()}
    return JSONResponse(Readiness(ready=ready, checks=checks).model_dump(mode="json"), status_code=200 if ready else 503)


@router.get("/metrics", summary="Prometheus metrics (needs an API key unless metrics_public)",
            response_class=Response, responses={200: {"content": {"text/plain": {}}}})
def prometheus(request: Request,
               _declared: HTTPAuthorizationCredentials | None = Depends(bearer_scheme)) -> Response:
    ctx = service_context(request)
    if not ctx.settings.metrics_public:
        ctx.keys.authenticate(request.headers.get("authorization"))
    return Response(generate_latest(ctx.metrics.registry), media_type=CONTENT_TYPE_LATEST)
