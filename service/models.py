"""The service's own response models (health and readiness): the job API's models are the wire models of
``egomotion.protocol.jobs``, shared with the SDK."""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel


class Check(BaseModel):
    ok: bool
    reason: str | None = None


class Readiness(BaseModel):
    ready: bool
    checks: dict[str, Check]


class Health(BaseModel):
    status: Literal["ok"] = "ok"
