"""Uploaded inputs: safe extraction of zip / tar archives and finding the input inside (a KITTI layout, or a ROS
bag, EuRoC folder or stereo folder as it is: :func:`locate_input`).

Nothing in an archive can write outside the destination: absolute names, ``..``, backslashes, links
(symbolic or hard), devices and FIFOs are refused, the whole archive with them. Expansion is bounded by
the actual bytes written (total, compression ratio, member count), not by what the headers claim. The ratio is
per member for zip (each member is compressed on its own) and over the whole archive for tar (a ``.tar.gz`` is
one compressed stream, so its members have no compressed size of their own).
"""
from __future__ import annotations

import os
import shutil
import stat
import tarfile
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO

_CHUNK = 1024 * 1024


class UploadError(ValueError):
    """An upload that is refused; ``field`` names the request field, ``slug`` the problem type."""

    def __init__(self, detail: str, *, field: str = "archive", slug: str = "unsafe-archive",
                 status: int = 422) -> None:
        super().__init__(detail)
        self.detail, self.field, self.slug, self.status = detail, field, slug, status


@dataclass(frozen=True)
class ExtractLimits:
    max_bytes: int  # total bytes all members may expand to
    max_members: int
    max_ratio: float  # uncompressed / compressed: of one zip member, of the whole tar archive (bombs)


@dataclass(frozen=True)
class ExtractReport:
    files: int
    bytes: int
    kind: str  # "zip" or "tar"


def archive_kind(path: Path) -> str:
    """``zip`` or ``tar`` (plain, gz, bz2, xz), by content, not by name."""
    if zipfile.is_zipfile(path):
        return "zip"
    try:
        if tarfile.is_tarfile(path):
            return "tar"
    except (OSError, tarfile.TarError, EOFError):
        pass
    raise UploadError("archive is neither a zip nor a tar (.tar, .tar.gz, .tar.bz2, .tar.xz) file",
                      slug="unsupported-archive", status=415)


def safe_member_path(name: str) -> PurePosixPath | None:
    """The relative path an entry may be written to; ``None`` for the archive root itself.

    Raises ``UploadError`` naming the entry for anything that could leave the destination."""
    if "\x00" in name:
        raise UploadError(f"archive entry {name!r} has a NUL character in its name")
    if "\\" in name:
        raise UploadError(f"archive entry {name!r} has a backslash in its name (path separators must be '/')")
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        raise UploadError(f"archive entry {name!r} is an absolute path")
    parts = [p for p in PurePosixPath(name).parts if p not in ("", ".")]
    if ".." in parts:
        raise UploadError(f"archive entry {name!r} leaves the archive ('..' path traversal)")
    if not parts:
        return None
    return PurePosixPath(*parts)


class _Budget:
    """Counts members and written bytes against the limits."""

    def __init__(self, limits: ExtractLimits, archive_bytes: int) -> None:
        self.limits, self.members, self.bytes, self.files = limits, 0, 0, 0
        self.archive_bytes = archive_bytes  # the size of the archive file as uploaded

    def member(self, name: str) -> None:
        self.members += 1
        if self.members > self.limits.max_members:
            raise UploadError(f"archive has more than {self.limits.max_members} entries", slug="archive-too-large",
                              status=413)

    def write(self, source: BinaryIO, target: Path, name: str, compressed_size: int | None) -> None:
        """Copy one member, stopping as soon as a limit is passed (headers are not trusted).

        ``compressed_size`` is the member's own (zip); None for a tar member, whose ratio counts against the
        whole archive: everything written so far over the archive's size."""
        fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
        written = 0
        with os.fdopen(fd, "wb") as out:
            while chunk := source.read(_CHUNK):
                written += len(chunk)
                self.bytes += len(chunk)
                if self.bytes > self.limits.max_bytes:
                    raise UploadError(f"archive expands to more than {self.limits.max_bytes} bytes "
                                      f"(stopped at entry {name!r})", slug="archive-too-large", status=413)
                if compressed_size is not None and written > 1_000_000 and \
                        written > self.limits.max_ratio * max(compressed_size, 1):
                    raise UploadError(f"archive entry {name!r} expands more than {self.limits.max_ratio:g} times "
                                      f"(a compression bomb?)", slug="archive-too-large", status=413)
                if compressed_size is None and self.bytes > 1_000_000 and \
                        self.bytes > self.limits.max_ratio * max(self.archive_bytes, 1):
                    raise UploadError(f"archive expands more than {self.limits.max_ratio:g} times its size "
                                      f"(stopped at entry {name!r}; a compression bomb?)", slug="archive-too-large",
                                      status=413)
                out.write(chunk)
        self.files += 1


def _prepare_target(dest: Path, rel: PurePosixPath, name: str) -> Path:
    target = dest.joinpath(*rel.parts)
    # Only this function creates folders, and never links, so resolving stays inside dest; checked anyway.
    target.parent.mkdir(parents=True, exist_ok=True)
    if not target.parent.resolve().is_relative_to(dest.resolve()):
        raise UploadError(f"archive entry {name!r} leaves the archive")
    if target.exists():
        raise UploadError(f"archive entry {name!r} appears twice")
    return target


def _extract_zip(path: Path, dest: Path, budget: _Budget) -> None:
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            budget.member(info.filename)
            rel = safe_member_path(info.filename)
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise UploadError(f"archive entry {info.filename!r} is a symbolic link (links are not accepted)")
            if info.flag_bits & 0x1:
                raise UploadError(f"archive entry {info.filename!r} is encrypted")
            if info.is_dir():
                if rel is not None:
                    dest.joinpath(*rel.parts).mkdir(parents=True, exist_ok=True)
                continue
            if stat.S_IFMT(mode) and not stat.S_ISREG(mode):
                raise UploadError(f"archive entry {info.filename!r} is not a regular file")
            if rel is None:
                raise UploadError(f"archive entry {info.filename!r} has no name")
            target = _prepare_target(dest, rel, info.filename)
            with archive.open(info) as source:
                budget.write(source, target, info.filename, info.compress_size)


def _extract_tar(path: Path, dest: Path, budget: _Budget) -> None:
    with tarfile.open(path, "r:*") as archive:
        while (member := archive.next()) is not None:  # streaming: no full member list in memory
            budget.member(member.name)
            rel = safe_member_path(member.name)
            if member.issym() or member.islnk():
                raise UploadError(f"archive entry {member.name!r} is a link to {member.linkname!r} "
                                  f"(links are not accepted)")
            if member.isdir():
                if rel is not None:
                    dest.joinpath(*rel.parts).mkdir(parents=True, exist_ok=True)
                continue
            if not member.isfile():
                raise UploadError(f"archive entry {member.name!r} is not a regular file (device, FIFO, ...)")
            if rel is None:
                raise UploadError(f"archive entry {member.name!r} has no name")
            target = _prepare_target(dest, rel, member.name)
            source = archive.extractfile(member)
            if source is None:
                raise UploadError(f"archive entry {member.name!r} cannot be read")
            with source:
                budget.write(source, target, member.name, None)


def extract_archive(path: str | Path, dest: str | Path, limits: ExtractLimits) -> ExtractReport:
    """Extract ``path`` (zip or tar) into the new folder ``dest``; on any refusal ``dest`` is removed."""
    path, dest = Path(path), Path(dest)
    kind = archive_kind(path)
    dest.mkdir(parents=True, exist_ok=False)
    budget = _Budget(limits, path.stat().st_size)
    try:
        if kind == "zip":
            _extract_zip(path, dest, budget)
        else:
            _extract_tar(path, dest, budget)
    except UploadError:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError, RuntimeError, ValueError) as exc:
        shutil.rmtree(dest, ignore_errors=True)
        raise UploadError(f"archive is corrupt or truncated: {exc}", slug="corrupt-archive") from None
    return ExtractReport(budget.files, budget.bytes, kind)


def _visible(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if not p.name.startswith((".", "__MACOSX")))


def _sequence_dirs(dataset: Path) -> list[str]:
    seqs = dataset / "sequences"
    return sorted(p.name for p in _visible(seqs) if p.is_dir()) if seqs.is_dir() else []


def locate_dataset(root: str | Path, sequence: str | None) -> tuple[Path, str]:
    """Find the KITTI layout in an extracted upload: ``(dataset root, sequence name)``.

    Accepted: ``sequences/SS/...`` (optionally ``poses/SS.txt``) at the top or inside one top folder, or a
    bare sequence folder (``calib.txt``, ``image_0``, ``image_1``; ground truth as ``poses.txt``), which is
    arranged as ``sequences/<sequence>``."""
    root = Path(root)
    base = root
    for _ in range(2):  # descend through single wrapping folders (e.g. "upload/")
        entries = _visible(base)
        if (base / "sequences").is_dir() or (base / "calib.txt").is_file() or len(entries) != 1 or \
                not entries[0].is_dir():
            break
        base = entries[0]

    if (base / "sequences").is_dir():
        found = _sequence_dirs(base)
        if not found:
            raise UploadError("archive has a sequences/ folder with no sequence in it")
        if sequence is None:
            if len(found) > 1:
                raise UploadError(f"archive holds sequences {', '.join(found)}: name one", field="sequence",
                                  slug="sequence-not-found")
            return base, found[0]
        if sequence not in found:
            raise UploadError(f"sequence {sequence!r} is not in the archive (it has {', '.join(found)})",
                              field="sequence", slug="sequence-not-found")
        return base, sequence

    if (base / "calib.txt").is_file():
        name = sequence or (base.name if base != root else None)
        if name is None:
            raise UploadError("archive is a bare sequence folder: give its name in the 'sequence' field",
                              field="sequence", slug="sequence-not-found")
        dataset = root / ".dataset"
        (dataset / "sequences").mkdir(parents=True)
        moved = dataset / "sequences" / name
        if base == root:
            moved.mkdir()
            for entry in _visible(root):
                entry.rename(moved / entry.name)
        else:
            base.rename(moved)
        if (moved / "poses.txt").is_file():
            (dataset / "poses").mkdir()
            shutil.copyfile(moved / "poses.txt", dataset / "poses" / f"{name}.txt")
        return dataset, name

    raise UploadError("archive has no KITTI sequence nor any other input this service reads: expected "
                      "sequences/SS/{calib.txt,image_0,image_1} or a sequence folder with calib.txt, a ROS 2 bag "
                      "folder (metadata.yaml and its storage files), a ROS 1 .bag, an .mcap file, a EuRoC folder "
                      "(mav0/cam0, mav0/cam1) or a stereo folder (left/, right/) with its calibration file in it",
                      slug="not-a-sequence")


OTHER_INPUTS = ("bag", "euroc", "stereo-folder")  # what an upload may hold besides a KITTI layout


def _other_input(root: Path) -> Path | None:
    """The ROS bag, EuRoC folder or stereo folder an extracted upload is or holds alone (at the top or inside
    single wrapping folders), or None."""
    from egomotion.data.inputs import input_kind

    base = root
    for _ in range(3):
        if input_kind(base) in OTHER_INPUTS:
            return base
        entries = _visible(base)
        if len(entries) != 1:
            return None
        if input_kind(entries[0]) in OTHER_INPUTS:
            return entries[0]
        if not entries[0].is_dir():
            return None
        base = entries[0]
    return None


def locate_input(root: str | Path, sequence: str | None) -> tuple[Path, str | None]:
    """The input in an extracted upload: ``(path, sequence)``. A ROS bag (a ROS 2 bag folder, a ``.bag``, an
    ``.mcap``), EuRoC folder or stereo folder uploaded as it is: its path and ``sequence`` as given (which does not
    apply to it: opening it says so); else the KITTI layout :func:`locate_dataset` finds."""
    found = _other_input(Path(root))
    if found is not None:
        return found, sequence
    return locate_dataset(root, sequence)
