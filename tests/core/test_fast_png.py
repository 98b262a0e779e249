"""``egomotion.fast_png``: the same pixels as OpenCV for the PNGs it takes, None for every other or unsound one."""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from egomotion.fast_png import decode_png
from egomotion.images import ImageError, read_image


def _encode(image_bgr_or_grey: np.ndarray, filters: int) -> bytes:
    ok, blob = cv2.imencode(".png", image_bgr_or_grey, [cv2.IMWRITE_PNG_FILTER, filters])
    assert ok
    return blob.tobytes()


def _row_filters(data: bytes) -> set[int]:
    """The filter type of every row (for 8-bit images), read independently of the decoder under test."""
    position, idat, header = 8, b"", None
    while position < len(data):
        length, kind = struct.unpack(">I4s", data[position:position + 8])
        payload = data[position + 8:position + 8 + length]
        header = payload if kind == b"IHDR" else header
        idat += payload if kind == b"IDAT" else b""
        position += 12 + length
    width, height, _, colour = struct.unpack(">IIBB", header[:10])
    stride = width * (3 if colour == 2 else 1) + 1
    raw = zlib.decompress(idat)
    return {raw[y * stride] for y in range(height)}


@pytest.fixture(scope="module")
def texture() -> np.ndarray:
    rng = np.random.default_rng(4)
    smooth = cv2.GaussianBlur(rng.integers(0, 256, (61, 83, 3)).astype(np.uint8), (5, 5), 0)
    return np.ascontiguousarray(smooth)


def _decodes_exactly_as_opencv(paths: list[Path]) -> None:
    assert paths
    for path in paths:
        data = path.read_bytes()
        assert _row_filters(data) == {1}  # KITTI writes every row with the Sub filter: the fast case
        ours = decode_png(data)
        assert ours is not None, path
        np.testing.assert_array_equal(ours, cv2.imread(str(path), cv2.IMREAD_UNCHANGED))


def test_sample_frames_of_both_cameras_decode_exactly_as_opencv(sample_root):
    _decodes_exactly_as_opencv([path for camera in ("image_0", "image_1")
                                for path in sorted((sample_root / "sequences/06" / camera).glob("*.png"))[:3]])


def test_kitti_00_frames_decode_exactly_as_opencv(shared_data):
    right = shared_data / "kitti_odom_00_stereo_f000-099/sequences/00/image_1"
    _decodes_exactly_as_opencv(sorted(right.glob("*.png"))[:3])


@pytest.mark.parametrize("filters", [cv2.IMWRITE_PNG_FILTER_NONE, cv2.IMWRITE_PNG_FILTER_SUB,
                                     cv2.IMWRITE_PNG_FILTER_UP,
                                     cv2.IMWRITE_PNG_FILTER_NONE | cv2.IMWRITE_PNG_FILTER_SUB | cv2.IMWRITE_PNG_FILTER_UP])
def test_grey_and_rgb_with_none_sub_up_rows(texture, filters):
    for image in (cv2.cvtColor(texture, cv2.COLOR_BGR2GRAY), texture):
        data = _encode(image, filters)
        ours = decode_png(data)
        assert ours is not None
        expected = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)  # PNG order: RGB
        np.testing.assert_array_equal(ours, expected)


def test_mixed_rows_are_exercised(texture):
    mixed = cv2.IMWRITE_PNG_FILTER_NONE | cv2.IMWRITE_PNG_FILTER_SUB | cv2.IMWRITE_PNG_FILTER_UP
    assert len(_row_filters(_encode(texture, mixed))) > 1  # the row-by-row path, not only the Sub shortcut


def test_other_pngs_are_left_to_opencv(texture):
    grey = cv2.cvtColor(texture, cv2.COLOR_BGR2GRAY)
    paeth = _encode(grey, cv2.IMWRITE_PNG_FILTER_PAETH)
    assert 4 in _row_filters(paeth) and decode_png(paeth) is None
    assert decode_png(_encode(grey, cv2.IMWRITE_PNG_FILTER_AVG)) is None
    assert decode_png(_encode(grey.astype(np.uint16) * 200, cv2.IMWRITE_PNG_FILTER_SUB)) is None  # 16-bit
    assert decode_png(_encode(cv2.cvtColor(texture, cv2.COLOR_BGR2BGRA), cv2.IMWRITE_PNG_FILTER_SUB)) is None
    assert decode_png(cv2.imencode(".jpg", texture)[1].tobytes()) is None
    sub = _encode(grey, cv2.IMWRITE_PNG_FILTER_SUB)
    iend = sub.rindex(b"IEND") - 4
    trns = b"tRNS" + b"\x00\x07"  # grey value 7 is transparent: OpenCV would add an alpha channel
    with_trns = sub[:iend] + struct.pack(">I", 2) + trns + struct.pack(">I", zlib.crc32(trns)) + sub[iend:]
    assert decode_png(with_trns) is None
    ihdr = sub.index(b"IHDR")
    big = bytearray(sub)  # an IHDR twice as tall as the pixels: the stream inflates short
    big[ihdr + 8:ihdr + 12] = struct.pack(">I", grey.shape[0] * 2)
    big[ihdr + 17:ihdr + 21] = struct.pack(">I", zlib.crc32(bytes(big[ihdr:ihdr + 17])))
    assert decode_png(bytes(big)) is None
    short = bytearray(sub)  # half as tall: the stream would inflate further than the image
    short[ihdr + 8:ihdr + 12] = struct.pack(">I", grey.shape[0] // 2)
    short[ihdr + 17:ihdr + 21] = struct.pack(">I", zlib.crc32(bytes(short[ihdr:ihdr + 17])))
    assert decode_png(bytes(short)) is None


def test_unsound_bytes_give_none_and_read_image_names_the_file(texture, tmp_path):
    data = bytearray(_encode(texture, cv2.IMWRITE_PNG_FILTER_SUB))
    idat = data.index(b"IDAT")
    flipped = bytearray(data)
    flipped[idat + 20] ^= 0xFF  # inside the compressed pixels: the chunk's CRC no longer matches
    assert decode_png(bytes(flipped)) is None
    assert decode_png(bytes(data[: len(data) // 2])) is None  # truncated
    assert decode_png(bytes(data[:-12])) is None  # no IEND
    path = tmp_path / "broken.png"
    path.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(ImageError, match="broken.png"):
        read_image(path)
    path.write_bytes(b"")
    with pytest.raises(ImageError, match="unreadable image .*broken.png"):
        read_image(path)


def test_read_image_gives_rgb_either_way(texture, tmp_path):
    """The fast path (Sub rows) and OpenCV's (Paeth rows) give the same RGB array."""
    fast, slow = tmp_path / "sub.png", tmp_path / "paeth.png"
    fast.write_bytes(_encode(texture, cv2.IMWRITE_PNG_FILTER_SUB))
    slow.write_bytes(_encode(texture, cv2.IMWRITE_PNG_FILTER_PAETH))
    np.testing.assert_array_equal(read_image(fast), read_image(slow))
    np.testing.assert_array_equal(read_image(fast), cv2.cvtColor(texture, cv2.COLOR_BGR2RGB))
