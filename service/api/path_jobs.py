"""A job on an input already on the server: ``path`` (under the data root) and ``sequence`` checked, then queued.

``path`` is any input ``egomotion run --data PATH`` reads without further flags (``egomotion.data.inputs``): a KITTI
root (``sequence`` picks one; left out where it holds one), a ROS 2 bag folder, a ROS 1 ``.bag``, an ``.mcap``, a
EuRoC folder, a stereo folder with its calibration file in it."""
from __future__ import annotations

import uuid
from pathlib import Path

from egomotion.data.inputs import EXPECTED, input_kind
from egomotion.protocol.jobs import JobCreate

from ..context import ServiceContext
from ..errors import ProblemError
from ..security import Principal
from ..store import JobRecord
from .idempotency import replayed_job, request_hash
from .option_checks import check_options
from .queueing import enqueue, new_record
from .submitted_sequence import api_words, open_submitted_input


def resolve_data_path(data_root: Path, given: str) -> Path:
    """``given`` (relative to the data root, or absolute inside it) as a folder or file under the data root: 403
    outside it, 422 when it is nothing there or cannot be a path at all (a NUL, a name longer than the file system
    takes)."""
    root = data_root.resolve()
    if "\x00" in given:
        raise ProblemError(422, "path has a NUL character", field="path", slug="validation")
    try:
        candidate = (Path(given) if Path(given).is_absolute() else root / given).resolve()
        if not candidate.is_relative_to(root):
            raise ProblemError(403, f"path {given!r} is outside the server's data root", field="path",
                               slug="path-outside-data-root")
        is_folder, is_file = candidate.is_dir(), candidate.is_file()
    except OSError as exc:  # ENAMETOOLONG and kin: the file system's word on the path itself
        raise ProblemError(422, f"path {given!r} is not a usable path ({exc.strerror or type(exc).__name__})",
                           field="path", slug="invalid-path") from None
    if not (is_folder or is_file):
        raise ProblemError(422, f"path {given!r} is not a folder or file under the data root (expected "
                                f"{api_words(EXPECTED)})", field="path", slug="path-not-found")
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


def kitti_root(path: Path, body: JobCreate) -> tuple[Path, str | None]:
    """A KITTI input as (root, sequence): a root as given, a sequence folder ``ROOT/sequences/SS`` as its root and
    ``SS`` (a 422 when ``sequence`` names another)."""
    if (path / "sequences").is_dir():
        if body.sequence is not None:
            _sequence_folder_check(path, body)
        return path, body.sequence
    if body.sequence not in (None, path.name):
        raise ProblemError(422, f"path {body.path!r} is the folder of sequence {path.name!r}, not of "
                                f"{body.sequence!r}", field="sequence", slug="sequence-not-found")
    return path.parent.parent, path.name


def path_job(ctx: ServiceContext, principal: Principal, body: JobCreate, key: str | None) -> tuple[JobRecord, bool]:
    """Queue the job ``body`` describes (or return the one an earlier request with ``key`` made); a problem
    naming the field at fault otherwise. The record keeps the input's kind and, for a KITTI root, the root and
    its sequence (a KITTI job's record as it ever was)."""
    settings = ctx.settings
    digest = request_hash("path", body.model_dump(mode="json"))
    existing = replayed_job(ctx, principal, key, digest)
    if existing is not None:
        return existing, False
    if settings.data_root is None:
        raise ProblemError(422, "this server has no data root (EGOMOTION_DATA_ROOT): upload an archive instead",
                           field="path", slug="path-jobs-disabled")
    check_options(body.options, settings)
    path = resolve_data_path(settings.data_root, body.path)
    kind, name = input_kind(path), body.sequence
    if kind == "kitti":
        path, name = kitti_root(path, body)
    elif kind is None and body.sequence is not None and path.is_dir():  # meant as a KITTI root, as ever
        _sequence_folder_check(path, body)
    sequence = open_submitted_input(settings, path, name, "path", confine_to=settings.data_root.resolve())
    record = new_record(principal, uuid.uuid4().hex, "path", sequence.sequence, kind or "kitti", path, body.options,
                        len(sequence), key, digest)
    return enqueue(ctx, record, None)
