"""``Idempotency-Key``: a retried submission returns the job the first one made, a reused key is a 422."""
from __future__ import annotations

import hashlib
import json
from typing import Annotated, Any

from fastapi import Header

from ..context import ServiceContext
from ..errors import ProblemError
from ..security import Principal
from ..store import JobRecord

IdempotencyKey = Annotated[str | None, Header(alias="Idempotency-Key", min_length=1, max_length=255,
                                              pattern=r"^[\x21-\x7e]+$",
                                              description="retrying with the same key returns the same job")]


def key_reused(job_id: str) -> ProblemError:
    """The 422 of a key used before for a different request (``job_id``: that request's job)."""
    return ProblemError(422, "this Idempotency-Key was used for a different request", field="Idempotency-Key",
                        slug="idempotency-key-reused", job_id=job_id)


def request_hash(*parts: Any) -> str:
    """A digest of what a submission asked (bytes as they are, anything else as sorted JSON)."""
    digest = hashlib.sha256()
    for part in parts:
        digest.update(part if isinstance(part, bytes) else json.dumps(part, sort_keys=True).encode())
        digest.update(b"\x00")
    return digest.hexdigest()


def replayed_job(ctx: ServiceContext, principal: Principal, key: str | None, digest: str) -> JobRecord | None:
    """The job an earlier request with this key made (None without a key or without one); a 422 if that request
    was a different one."""
    if key is None:
        return None
    existing = ctx.store.find_idempotent(principal.owner, key)
    if existing is not None and existing.request_hash != digest:
        raise key_reused(existing.id)
    return existing
