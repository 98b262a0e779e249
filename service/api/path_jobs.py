"""A job on a sequence already on the server: ``path`` (under the data root) and ``sequence`` checked, then queued."""
from __future__ import annotations

import uuid
from pathlib import Path

from egomotion.protocol.jobs import JobCreate

from ..context import ServiceContext
from ..errors import ProblemError
from ..security import Principal
from ..store import JobRecord
from .idempotency import replayed_job, request_hash
from .option_checks import check_options
from .queueing import enqueue, new_record
from .submitted_sequence import open_submitted_sequence


def resolve_data_path(data_root: Path, given: str) -> Path:
    """``given`` (relative to the data root, or absolute inside it) as a folder under the data root: 403 outside
    it, 422 when it is no folder there or cannot be a path at all (a NUL, a name longer than the file system
    takes)."""
    root = data_root.resolve()
    if "\x00" in given:
        raise ProblemError(422, "path has a NUL character", field="path", slug="validation")
    try:
        candidate = (Path(given) if Path(given).is_absolute() else root / given).resolve()
        if not candidate.is_relative_to(root):
            raise ProblemError(403, f"path {given!r} is outside the server's data root", field="path",
                               slug="path-outside-data-root")
        is_folder = candidate.is_dir()
    except OSError as exc:  # ENAMETOOLONG and kin: the file system's word on the path itself
        raise ProblemError(422, f"path {given!r} is not a usable path ({exc.strerror or type(exc).__name__})",
                           field="path", slug="invalid-path") from None
    if not is_folder:
        raise ProblemError(422, f"path {given!r} is not a folder under the data root", field="path",
                           slug="path-not-found")
    return candidate


def _sequence_folder_check(folder: Path, body: JobCreate) -> None:
    """A 422 listing the sequences there when ``folder/sequences/SEQUENCE`` is not a folder."""
    if (folder / "sequences" / body.sequence).is_dir():
        return
    seqs = folder / "sequences"
    found = sorted(p.name for p in seqs.iterdir() if p.is_dir() and not p.name.startswith(".")) \
        if seqs.is_dir() else []
    has = f"it has {', '.join(found)}" if found else "it has no sequences/ folder with a sequence in it"
    raise ProblemError(422, f"no sequence {body.sequence!r} under {body.path!r}/sequences ({has})",
                       field="sequence", slug="sequence-not-found")


def path_job(ctx: ServiceContext, principal: Principal, body: JobCreate, key: str | None) -> tuple[JobRecord, bool]:
    """Queue the job ``body`` describes (or return the one an earlier request with ``key`` made); a problem
    naming the field at fault otherwise."""
    settings = ctx.settings
    digest = request_hash("path", body.model_dump(mode="json"))
    existing = replayed_job(ctx, principal, key, digest)
    if existing is not None:
        return existing, False
    if settings.data_root is None:
        raise ProblemError(422, "this server has no data root (EGOMOTION_DATA_ROOT): upload an archive instead",
                           field="path", slug="path-jobs-disabled")
    check_options(body.options, settings)
    folder = resolve_data_path(settings.data_root, body.path)
    _sequence_folder_check(folder, body)
    sequence = open_submitted_sequence(settings, folder, body.sequence, "path", confine_to=settings.data_root.resolve())
    record = new_record(principal, uuid.uuid4().hex, "path", body.sequence, folder, body.options, len(sequence),
                        key, digest)
    return enqueue(ctx, record, None)
