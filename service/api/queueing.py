"""A checked submission becomes a queued job: the queue's and the user's limits, then the store (idempotent)."""
from __future__ import annotations

import shutil
from pathlib import Path

from egomotion.protocol.jobs import JobOptions

from ..context import ServiceContext
from ..errors import ProblemError
from ..security import Principal
from ..store import IdempotencyConflict, JobRecord
from .idempotency import key_reused


def new_record(principal: Principal, job_id: str, source: str, sequence: str, kind: str, data_path: Path,
               options: JobOptions, frames: int, key: str | None, digest: str) -> JobRecord:
    """The record of a job on ``frames`` frames (``max_frames`` applied), queued; ``sequence`` is the KITTI
    sequence or the input's own name, ``kind`` what the input is (``egomotion.data.inputs.input_kind``)."""
    usable = frames if options.max_frames is None else min(frames, options.max_frames)
    return JobRecord(id=job_id, owner=principal.owner, state="queued", source=source, sequence=sequence[:64],
                     input_kind=kind,
                     data_path=str(data_path), options=options.model_dump(mode="json"), frames_total=usable - 1,
                     frames_done=0, attempts=0, restarted=False, cancel_requested=False,
                     idempotency_key=key, request_hash=digest)


def _remove(folder: Path | None) -> None:
    if folder is not None:
        shutil.rmtree(folder, ignore_errors=True)


def enqueue(ctx: ServiceContext, record: JobRecord, cleanup: Path | None) -> tuple[JobRecord, bool]:
    """Store ``record`` as queued and wake the executor; returns the job and whether it is new (False: the same
    retried request made it before). 503 when the queue is full, 429 past the user's quota; ``cleanup`` (an
    upload's folder) is removed whenever no new job keeps it."""
    if ctx.store.count_queued() >= ctx.settings.max_queued:
        _remove(cleanup)
        raise ProblemError(503, f"the queue is full ({ctx.settings.max_queued} jobs waiting); retry later",
                           slug="queue-full", headers={"Retry-After": "30"})
    active = ctx.store.count_active(record.owner)
    if active >= ctx.settings.max_active_per_user:  # one user's quota: the queue stays open to the others
        _remove(cleanup)
        raise ProblemError(429, f"you have {active} jobs queued or running, the most one user may have "
                                f"(max_active_per_user); retry when one has finished", slug="quota-exceeded",
                           headers={"Retry-After": "30"})
    try:
        job, created = ctx.store.create(record)
    except IdempotencyConflict as exc:
        _remove(cleanup)
        raise key_reused(exc.existing.id) from None
    if not created:  # lost a race with the same retried request
        _remove(cleanup)
    else:
        ctx.metrics.jobs_submitted.labels(record.source).inc()
        ctx.executor.wake()
    return job, created
