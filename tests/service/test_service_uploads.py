"""Safe extraction of uploaded archives and finding the KITTI layout inside (no server needed)."""
from __future__ import annotations

import io
import tarfile
import zipfile
from pathlib import Path

import pytest

from service.uploads import ExtractLimits, UploadError, extract_archive, locate_dataset, safe_member_path
from service_harness import sample_entries, tar_bytes, zip_bytes

LIMITS = ExtractLimits(max_bytes=50 * 1024 * 1024, max_members=100, max_ratio=200.0)


def _extract(tmp_path: Path, data: bytes, limits: ExtractLimits = LIMITS, name: str = "upload"):
    archive = tmp_path / f"{name}.bin"
    archive.write_bytes(data)
    return extract_archive(archive, tmp_path / name, limits)


@pytest.mark.parametrize("name, problem", [
    ("../evil.txt", "'..'"), ("a/../../evil.txt", "'..'"), ("/etc/passwd", "absolute"),
    ("C:/windows/evil", "absolute"), ("dir\\..\\evil", "backslash"), ("a\x00b", "NUL"),
])
def test_unsafe_names_are_refused(name: str, problem: str) -> None:
    with pytest.raises(UploadError) as err:
        safe_member_path(name)
    assert problem in err.value.detail and err.value.field == "archive"


def test_zip_with_traversal_is_refused_and_nothing_is_written(tmp_path: Path) -> None:
    entries = {"sequences/06/calib.txt": b"P0: 1", "../../outside.txt": b"pwned"}
    with pytest.raises(UploadError, match=r"\.\."):
        _extract(tmp_path, zip_bytes(entries))
    assert not (tmp_path / "upload").exists()
    assert not (tmp_path.parent / "outside.txt").exists() and not (tmp_path / "outside.txt").exists()


@pytest.mark.parametrize("make", [
    lambda: zip_bytes({"sequences/06/calib.txt": b"x"}, symlinks={"sequences/06/image_0": "/etc"}),
    lambda: tar_bytes({"sequences/06/calib.txt": b"x"}, symlinks={"sequences/06/image_0": "/etc"}),
    lambda: tar_bytes({"sequences/06/calib.txt": b"x"}, hardlinks={"sequences/06/link": "/etc/passwd"}),
], ids=["zip-symlink", "tar-symlink", "tar-hardlink"])
def test_links_are_refused(tmp_path: Path, make) -> None:
    with pytest.raises(UploadError, match="link") as err:
        _extract(tmp_path, make())
    assert err.value.field == "archive"
    assert not (tmp_path / "upload").exists()


def test_expansion_is_bounded_by_bytes_written(tmp_path: Path) -> None:
    bomb = io.BytesIO()
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("zeros.bin", b"\0" * (8 * 1024 * 1024))  # ~8 KB compressed, 1000x
    with pytest.raises(UploadError, match="expands more than") as err:
        _extract(tmp_path, bomb.getvalue(), name="ratio")
    assert err.value.status == 413
    small = ExtractLimits(max_bytes=1024 * 1024, max_members=100, max_ratio=1e9)
    with pytest.raises(UploadError, match="expands to more than"):
        _extract(tmp_path, bomb.getvalue(), small, name="total")


@pytest.mark.parametrize("mode", ["w:gz", "w:bz2", "w:xz"])
def test_tar_expansion_ratio_counts_against_the_whole_archive(tmp_path: Path, mode: str) -> None:
    """A tar's members have no compressed size of their own: the bound is bytes written over the archive's size."""
    bomb = io.BytesIO()
    with tarfile.open(fileobj=bomb, mode=mode) as archive:
        for i in range(4):  # ~KBs compressed, 32 MiB written if nothing stopped it
            info = tarfile.TarInfo(f"zeros{i}.bin")
            info.size = 8 * 1024 * 1024
            archive.addfile(info, io.BytesIO(b"\0" * info.size))
    with pytest.raises(UploadError, match="expands more than 200 times its size") as err:
        _extract(tmp_path, bomb.getvalue(), name="tarbomb")
    assert err.value.status == 413 and err.value.field == "archive"
    assert not (tmp_path / "tarbomb").exists()
    # a real sequence (PNG frames barely compress) passes the same bound
    assert _extract(tmp_path, tar_bytes(sample_entries(3)), name="fine").files == 7


def test_member_count_and_duplicates_are_bounded(tmp_path: Path) -> None:
    many = {f"f{i}.txt": b"x" for i in range(11)}
    with pytest.raises(UploadError, match="more than 10 entries"):
        _extract(tmp_path, zip_bytes(many), ExtractLimits(1 << 20, 10, 200.0), name="many")
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("a.txt", b"1")
        with pytest.warns(UserWarning):
            archive.writestr("a.txt", b"2")
    with pytest.raises(UploadError, match="twice"):
        _extract(tmp_path, buffer.getvalue(), name="dup")


def test_garbage_is_not_an_archive(tmp_path: Path) -> None:
    with pytest.raises(UploadError, match="neither a zip nor a tar") as err:
        _extract(tmp_path, b"definitely not an archive" * 100)
    assert err.value.status == 415


@pytest.mark.parametrize("prefix", ["", "upload/", "a/b/"])
def test_layout_found_at_top_or_inside_one_folder(tmp_path: Path, prefix: str) -> None:
    report = _extract(tmp_path, tar_bytes(sample_entries(2, prefix)))
    assert report.files == 5 and report.kind == "tar"
    root, name = locate_dataset(tmp_path / "upload", None)
    assert name == "06" and (root / "sequences" / "06" / "calib.txt").is_file()
    with pytest.raises(UploadError, match="'07' is not in the archive") as err:
        locate_dataset(tmp_path / "upload", "07")
    assert err.value.field == "sequence"


def test_bare_sequence_folder_is_arranged(tmp_path: Path) -> None:
    entries = {k.replace("sequences/06/", "drive/"): v for k, v in sample_entries(2).items()}
    _extract(tmp_path, zip_bytes(entries))
    root, name = locate_dataset(tmp_path / "upload", None)
    assert name == "drive" and (root / "sequences" / "drive" / "image_0" / "000001.png").is_file()

    from egomotion.data.kitti import open_kitti_sequence

    assert len(open_kitti_sequence(root, name)) == 2


def test_archive_without_a_sequence_is_refused(tmp_path: Path) -> None:
    _extract(tmp_path, zip_bytes({"readme.txt": b"hello", "other/x.txt": b"y"}))
    with pytest.raises(UploadError, match="no KITTI sequence"):
        locate_dataset(tmp_path / "upload", None)
