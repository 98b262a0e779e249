"""What routes depend on: the service context, the authenticated caller and the jobs they may see.

Every router (``service.api``, ``service.dashboard``) takes these from here; nothing imports ``service.app``.
"""
from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials

from .context import ServiceContext
from .errors import ProblemError
from .security import Principal, bearer_scheme
from .sessions import CSRF_HEADER, SESSION_COOKIE, cookie_principal
from .store import JobRecord

JOB_ID_PATTERN = r"^[0-9a-f]{32}$"


def service_context(request: Request) -> ServiceContext:
    """The context ``create_app`` built (``app.state.service``)."""
    return request.app.state.service


def require_principal(request: Request,
                      _declared: HTTPAuthorizationCredentials | None = Depends(bearer_scheme)) -> Principal:
    """The authenticated caller, by ``Authorization: Bearer`` or, without that header, by the dashboard's session
    cookie (then state-changing requests need its CSRF token); a 401 (or 403) problem otherwise."""
    ctx = service_context(request)
    authorization = request.headers.get("authorization")
    cookie = request.cookies.get(SESSION_COOKIE)
    if authorization is None and cookie:
        return cookie_principal(request.method, cookie, request.headers.get(CSRF_HEADER), ctx.sessions, ctx.keys)
    return ctx.keys.authenticate(authorization)


Context = Annotated[ServiceContext, Depends(service_context)]
Caller = Annotated[Principal, Depends(require_principal)]


def visible_job(ctx: ServiceContext, job_id: str, principal: Principal) -> JobRecord:
    """The job if this caller may see it; 404 otherwise (other users' jobs do not exist for them)."""
    job = ctx.store.get(job_id) if len(job_id) <= 64 else None
    if job is None or not principal.may_see(job.owner):
        raise ProblemError(404, f"no job {job_id!r}", field="job_id", slug="job-not-found")
    return job
