"""A job on an uploaded archive: stored, extracted within the limits, its input (a KITTI sequence, a ROS bag, a
EuRoC or stereo folder as it is) checked, then queued."""
from __future__ import annotations

import hashlib
import shutil
import uuid

from starlette.datastructures import UploadFile

from egomotion.data.inputs import input_kind
from egomotion.protocol.jobs import JobOptions

from ..context import ServiceContext
from ..errors import ProblemError
from ..runner import job_paths
from ..security import Principal
from ..store import JobRecord
from ..uploads import ExtractLimits, UploadError, extract_archive, locate_input
from .idempotency import replayed_job, request_hash
from .option_checks import check_options
from .queueing import enqueue, new_record
from .submitted_sequence import open_submitted_input

_CHUNK = 1024 * 1024


def upload_job(ctx: ServiceContext, principal: Principal, archive: UploadFile, sequence: str | None,
               options: JobOptions, key: str | None) -> tuple[JobRecord, bool]:
    """Queue a job on ``archive`` (or return the one an earlier request with ``key`` made); the job's folder is
    removed again whenever the upload is refused."""
    settings = ctx.settings
    digest = hashlib.sha256()
    archive.file.seek(0)
    while chunk := archive.file.read(_CHUNK):
        digest.update(chunk)
    submission = request_hash("upload", digest.hexdigest(), sequence, options.model_dump(mode="json"))
    existing = replayed_job(ctx, principal, key, submission)
    if existing is not None:
        return existing, False
    check_options(options, settings)
    job_id = uuid.uuid4().hex
    paths = job_paths(settings, job_id)
    paths.root.mkdir(parents=True)
    try:
        stored = paths.root / "upload.archive"
        archive.file.seek(0)
        with open(stored, "wb") as out:
            shutil.copyfileobj(archive.file, out, _CHUNK)
        limits = ExtractLimits(settings.max_extracted_bytes, settings.max_archive_members,
                               settings.max_compression_ratio)
        extract_archive(stored, paths.input, limits)
        stored.unlink()
        dataset, name = locate_input(paths.input, sequence)
        opened = open_submitted_input(settings, dataset, name, "archive", confine_to=paths.root,
                                      shown={paths.input: "<archive>"})
        record = new_record(principal, job_id, "upload", opened.sequence, input_kind(dataset) or "kitti", dataset,
                            options, len(opened), key, submission)
    except UploadError as exc:
        shutil.rmtree(paths.root, ignore_errors=True)
        raise ProblemError(exc.status, exc.detail, field=exc.field, slug=exc.slug) from None
    except BaseException:
        shutil.rmtree(paths.root, ignore_errors=True)
        raise
    return enqueue(ctx, record, paths.root)
