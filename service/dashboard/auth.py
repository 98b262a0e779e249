"""Sign-in and sign-out of the dashboard, and the dependency every page uses to know who is looking.

Signing in checks the key with the API's own ``KeyRing`` and opens a server-side session
(``service.sessions``); the browser gets only an HttpOnly, SameSite=Strict cookie with an expiry. The sign-in
form is protected by a double-submit token (a short-lived cookie and a hidden field that must match), the
sign-out form by the session's CSRF token. A page without a valid session redirects to the sign-in page.
"""
from __future__ import annotations

import secrets
from urllib.parse import quote

from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import RedirectResponse, Response

from ..errors import ProblemError
from ..sessions import CSRF_FIELD, SESSION_COOKIE, Session, current_session, tokens_match
from .render import render

router = APIRouter(prefix="/ui", include_in_schema=False)
LOGIN_CSRF_COOKIE = "egomotion_login_csrf"
LOGIN_CSRF_TTL_S = 3600
_MAX_FORM_BYTES = 16 * 1024


class SignInRequired(Exception):
    """Raised by :func:`page_session` for a page seen without a valid session: answered by a redirect."""

    def __init__(self, next_path: str) -> None:
        super().__init__(next_path)
        self.next_path = next_path


def safe_next(value: str | None) -> str:
    """Where to go after signing in: a dashboard path only (never another site)."""
    if value and value.startswith("/ui/") and not value.startswith("//") and "\\" not in value \
            and not value.startswith("/ui/login"):
        return value
    return "/ui/jobs"


def sign_in_redirect(exc: SignInRequired) -> RedirectResponse:
    return RedirectResponse(f"/ui/login?next={quote(exc.next_path, safe='/')}", status_code=303)


async def page_session(request: Request) -> Session:
    """FastAPI dependency of every dashboard page: the signed-in session, else a redirect to the sign-in page."""
    ctx = request.app.state.service
    session = await run_in_threadpool(current_session, request.cookies.get(SESSION_COOKIE), ctx.sessions, ctx.keys)
    if session is None:
        raise SignInRequired(request.url.path)
    return session


async def _form(request: Request) -> dict[str, str]:
    """A small urlencoded form (the sign-in and sign-out forms); 413 past 16 KiB."""
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > _MAX_FORM_BYTES:
        raise ProblemError(413, "form is too large", field="body", slug="upload-too-large")
    async with request.form(max_files=0, max_fields=8) as form:
        return {k: v for k, v in form.items() if isinstance(v, str)}


def _login_page(request: Request, status: int, error: str | None = None, next_path: str = "/ui/jobs",
                notice: str | None = None) -> Response:
    token = secrets.token_urlsafe(32)
    response = render(request, "login.html", {"login_csrf": token, "error": error, "next": next_path,
                                               "notice": notice}, status_code=status)
    _set_cookie(request, response, LOGIN_CSRF_COOKIE, token, LOGIN_CSRF_TTL_S, path="/ui/login")
    return response


def _set_cookie(request: Request, response: Response, name: str, value: str, max_age: int, path: str = "/") -> None:
    settings = request.app.state.service.settings
    response.set_cookie(name, value, max_age=max_age, expires=max_age, path=path, httponly=True,
                        samesite="strict", secure=settings.session_cookie_secure)


@router.get("/login")
async def login_form(request: Request, next: str | None = None, signed_out: bool = False) -> Response:
    ctx = request.app.state.service
    if await run_in_threadpool(current_session, request.cookies.get(SESSION_COOKIE), ctx.sessions, ctx.keys):
        return RedirectResponse(safe_next(next), status_code=303)
    return _login_page(request, 200, next_path=safe_next(next), notice="Signed out." if signed_out else None)


@router.post("/login")
async def login(request: Request) -> Response:
    form = await _form(request)
    next_path = safe_next(form.get("next"))
    if not tokens_match(form.get(CSRF_FIELD), request.cookies.get(LOGIN_CSRF_COOKIE, "")):
        return _login_page(request, 403, "The sign-in form expired or came from elsewhere: please try again.",
                           next_path)
    key = form.get("api_key", "").strip()
    if not key:
        return _login_page(request, 422, "Enter an API key.", next_path)
    ctx = request.app.state.service
    try:
        principal = ctx.keys.authenticate(f"Bearer {key}")
    except ProblemError:
        return _login_page(request, 401, "Unknown API key: check it and try again.", next_path)
    previous = request.cookies.get(SESSION_COOKIE)
    if previous:  # signing in again replaces the browser's session (a new token: no session fixation)
        await run_in_threadpool(ctx.sessions.delete, previous)
    token, _record = await run_in_threadpool(ctx.sessions.create, principal.owner)
    response = RedirectResponse(next_path, status_code=303)
    _set_cookie(request, response, SESSION_COOKIE, token, int(ctx.sessions.ttl_s))
    response.delete_cookie(LOGIN_CSRF_COOKIE, path="/ui/login", httponly=True, samesite="strict")
    return response


@router.post("/logout")
async def logout(request: Request, session: Session = Depends(page_session)) -> Response:
    form = await _form(request)
    if not tokens_match(form.get(CSRF_FIELD), session.csrf):
        raise ProblemError(403, "sign-out needs the page's CSRF token", field=CSRF_FIELD, slug="csrf-token-invalid")
    ctx = request.app.state.service
    await run_in_threadpool(ctx.sessions.delete, request.cookies.get(SESSION_COOKIE, ""))
    response = RedirectResponse("/ui/login?signed_out=true", status_code=303)
    response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")
    return response
