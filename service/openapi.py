"""The service's OpenAPI document: FastAPI's, saying what is served.

Every error is an RFC 9457 problem served as ``application/problem+json`` (``service.errors``), so every error
response is documented so, whichever model a route declared for it; ``POST /v1/jobs`` gets its two bodies (a JSON
path job or a multipart upload), which it reads itself.
"""
from __future__ import annotations

import json
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from egomotion.protocol.jobs import SEQUENCE_PATTERN, JobCreate, Problem

from .errors import PROBLEM_JSON

_PROBLEM_REF = "#/components/schemas/Problem"
_ERROR_SCHEMAS = ("Problem", "HTTPValidationError")  # FastAPI's 422 model: answered as a problem too
_DESCRIPTIONS = {400: "malformed request", 401: "missing or unknown API key", 403: "forbidden",
                 404: "not found", 408: "the request body stalled", 409: "conflict with the job's state",
                 413: "request body too large", 415: "unsupported media type", 422: "invalid request",
                 429: "too many jobs of yours", 503: "the queue is full"}


def problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` of a route for these error statuses: each a problem document."""
    return {code: {"model": Problem, "description": _DESCRIPTIONS.get(code, "error")} for code in codes}


def _as_problems(schema: dict[str, Any]) -> None:
    """Every error response whose model is a problem (or FastAPI's validation error) documented as served."""
    for operations in schema.get("paths", {}).values():
        for operation in operations.values():
            for status, response in operation.get("responses", {}).items():
                if str(status)[:1] not in ("4", "5"):
                    continue
                refs = [media.get("schema", {}).get("$ref", "") for media in response.get("content", {}).values()]
                if any(ref.rsplit("/", 1)[-1] in _ERROR_SCHEMAS for ref in refs):
                    response["content"] = {PROBLEM_JSON: {"schema": {"$ref": _PROBLEM_REF}}}
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    components["Problem"] = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
    fastapi_own = ("HTTPValidationError", "ValidationError")
    rest = {name: value for name, value in components.items() if name not in fastapi_own}
    used = json.dumps({"paths": schema.get("paths", {}), "components": rest})
    if '/HTTPValidationError"' not in used:  # no response uses FastAPI's validation error model any more
        for name in fastapi_own:
            components.pop(name, None)

def _job_bodies(schema: dict[str, Any]) -> None:
    """The two bodies of ``POST /v1/jobs``: JSON (``JobCreate``) or a multipart upload (``JobUpload``)."""
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    body = JobCreate.model_json_schema(ref_template="#/components/schemas/{model}")
    components.update(body.pop("$defs", {}))
    components["JobCreate"] = body
    components["JobUpload"] = {
        "type": "object", "required": ["archive"],
        "properties": {
            "archive": {"type": "string", "format": "binary",
                        "description": "zip or tar (.gz/.bz2/.xz) of a KITTI-layout sequence, or of a ROS bag, EuRoC "
                                       "folder or stereo folder as it is"},
            "sequence": {"type": "string", "pattern": SEQUENCE_PATTERN,
                         "description": "KITTI sequence name (optional when the archive holds one; none for "
                                        "any other input)"},
            "options": {"type": "string", "description": "JobOptions as a JSON object string"},
        },
    }
    schema["paths"]["/v1/jobs"]["post"]["requestBody"] = {"required": True, "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/JobCreate"}},
        "multipart/form-data": {"schema": {"$ref": "#/components/schemas/JobUpload"}},
    }}


def service_openapi(app: FastAPI) -> dict[str, Any]:
    """The OpenAPI document of ``app`` (built once, then cached on it)."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    _job_bodies(schema)
    _as_problems(schema)
    app.openapi_schema = schema
    return schema
