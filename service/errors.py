"""Every error as an RFC 9457 problem (``application/problem+json``) naming the field at fault."""
from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger(__name__)

PROBLEM_JSON = "application/problem+json"
_TITLES = {400: "Bad Request", 401: "Unauthorized", 403: "Forbidden", 404: "Not Found",
           405: "Method Not Allowed", 406: "Not Acceptable", 408: "Request Timeout", 409: "Conflict", 413: "Content Too Large",
           415: "Unsupported Media Type", 422: "Unprocessable Content", 429: "Too Many Requests",
           500: "Internal Server Error", 503: "Service Unavailable"}


def hide_paths(message: str, settings: Any, first: dict[Any, str] | None = None) -> str:
    """``message`` with the server's own folders (results, data root, models) replaced by placeholders: what a
    job's error or a problem's detail may show a client (docs/service.md: messages never show server paths).
    ``first``: more specific folders (a job's upload, shown as ``<archive>``), replaced before those."""
    from pathlib import Path

    folders = [*(first or {}).items(), (settings.resolved_results_dir, "<results>"),
               (settings.data_root, "<data root>"), (settings.models_dir, "<models>")]
    for folder, shown in folders:
        if folder is None:
            continue
        for spelling in {str(Path(folder)), str(Path(folder).resolve())}:
            message = message.replace(spelling, shown)
    return message


def problem_type(slug: str) -> str:
    """Problem type URI, e.g. ``urn:egomotion:problem:unsafe-archive``."""
    return f"urn:egomotion:problem:{slug}"


class ProblemError(Exception):
    """Raise anywhere in a request to answer with a problem document."""

    def __init__(self, status: int, detail: str, *, field: str | None = None, slug: str | None = None,
                 title: str | None = None, headers: dict[str, str] | None = None, **extra: Any) -> None:
        super().__init__(detail)
        self.status, self.detail, self.field = status, detail, field
        self.type = problem_type(slug) if slug else "about:blank"
        self.title = title or _TITLES.get(status, "Error")
        self.headers = headers or {}
        self.extra = extra


def problem_response(request: Request | None, status: int, title: str, detail: str | None, *,
                     type_: str = "about:blank", field: str | None = None, headers: dict[str, str] | None = None,
                     **extra: Any) -> JSONResponse:
    body: dict[str, Any] = {"type": type_, "title": title, "status": status, "detail": detail}
    if request is not None:
        body["instance"] = request.url.path
    if field is not None:
        body["field"] = field
    body.update({k: v for k, v in extra.items() if v is not None})
    return JSONResponse(body, status_code=status, media_type=PROBLEM_JSON, headers=headers)


def _field_name(loc: tuple | list) -> tuple[str, str | None]:
    """``("body", "options", "size")`` -> ``("options.size", "body")``."""
    parts = [str(p) for p in loc]
    where = parts[0] if parts and parts[0] in ("body", "query", "path", "header", "cookie") else None
    name = ".".join(parts[1:] if where else parts)
    return name or (where or "body"), where


def validation_problem(request: Request | None, errors: list[dict[str, Any]]) -> JSONResponse:
    """422 from pydantic errors: ``field`` is the first offender, ``errors`` lists them all."""
    cleaned = []
    for err in errors:
        name, where = _field_name(err.get("loc", ()))
        cleaned.append({"field": name, "in": where, "message": err.get("msg", ""), "type": err.get("type")})
    first = cleaned[0] if cleaned else {"field": None, "message": "invalid request"}
    detail = "; ".join(f"{e['field']}: {e['message']}" for e in cleaned[:5]) or "invalid request"
    return problem_response(request, 422, "Unprocessable Content", detail, type_=problem_type("validation"),
                            field=first["field"], errors=cleaned)


def install_problem_handlers(app: FastAPI) -> None:
    """Route ProblemError, validation errors, HTTP errors and crashes to problem documents."""

    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(request, exc.status, exc.title, exc.detail, type_=exc.type, field=exc.field,
                                headers=exc.headers, **exc.extra)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        return validation_problem(request, list(exc.errors()))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        return problem_response(request, exc.status_code, _TITLES.get(exc.status_code, "Error"), detail,
                                headers=dict(exc.headers or {}))

    @app.exception_handler(Exception)
    async def _crash(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(request, 500, "Internal Server Error",
                                f"the server failed on this request ({type(exc).__name__}); it keeps running")
