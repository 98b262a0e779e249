"""A faster decoder for the PNGs that cameras and KITTI write: 8-bit grey or RGB, not interlaced, rows filtered
with None, Sub or Up. Everything else (and anything odd) is left to OpenCV: :func:`decode_png` returns None.

Why: at 448x128 decoding the two 1241x376 PNGs of a KITTI frame was ~8 of the ~47 ms of CPU a frame, and 3.3 of
each 4 ms went to zlib's inflate. ISA-L's inflate (``isal``, the same DEFLATE stream) takes 1.0 ms, and KITTI's
rows all use the Sub filter, whose reversal is one running sum per row (numpy, 1 ms): 2.2 instead of 4.3 ms an
image (docs/benchmarks.md). The output equals OpenCV's to the byte (tests/core/test_fast_png.py), except that colour
comes as RGB, the order PNG stores (OpenCV's is BGR).

Integrity is checked as libpng does: every chunk's CRC, the zlib stream's Adler-32 and the inflated size;
any mismatch returns None and OpenCV then reports the file.
"""
from __future__ import annotations

import struct
import zlib

import numpy as np

try:  # ISA-L: without it zlib's inflate would leave nothing to gain over OpenCV, which is used instead
    from isal import isal_zlib
except ImportError:  # pragma: no cover - isal ships wheels for the platforms we support
    isal_zlib = None

SIGNATURE = b"\x89PNG\r\n\x1a\n"
_CHANNELS = {0: 1, 2: 3}  # PNG colour type -> channels: grey, RGB (palette, alpha and 16-bit: OpenCV)
_NONE, _SUB, _UP = 0, 1, 2
MAX_BYTES = 1 << 30  # larger images are left to OpenCV and its own limit (CV_IO_MAX_IMAGE_PIXELS)


def decode_png(data: bytes | bytearray | memoryview) -> np.ndarray | None:
    """``uint8`` HxW (grey) or HxWx3 (RGB) from PNG bytes, or None where this fast path does not apply or the
    bytes are not a sound PNG (the caller then decodes with OpenCV, which names the problem)."""
    if isal_zlib is None or bytes(data[:8]) != SIGNATURE:  # bytes, bytearray or memoryview
        return None
    header, compressed = _chunks(data)
    if header is None:
        return None
    width, height, bit_depth, colour, compression, filter_method, interlace = struct.unpack(">IIBBBBB", header)
    channels = _CHANNELS.get(colour)
    if (channels is None or bit_depth != 8 or (compression, filter_method, interlace) != (0, 0, 0)
            or not 0 < width * height * channels <= MAX_BYTES):
        return None
    row_bytes = width * channels
    expected = height * (row_bytes + 1)
    inflater = isal_zlib.decompressobj()
    try:  # at most the image's size (a stream that inflates further is no sound PNG); checks the Adler-32
        raw = inflater.decompress(compressed, expected + 1)
    except Exception:  # noqa: BLE001 - isal's error types vary by version; any failure means OpenCV decides
        return None
    if len(raw) != expected or not inflater.eof:
        return None
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(height, row_bytes + 1)
    filters = rows[:, 0]
    if not np.isin(filters, (_NONE, _SUB, _UP)).all():
        return None  # Average or Paeth rows (or invalid types): libpng's job
    pixels = rows[:, 1:].reshape(height, width, channels)
    if (filters == _SUB).all():  # KITTI: one running sum per row and channel, modulo 256
        image = np.cumsum(pixels, axis=1, dtype=np.uint8)
    else:
        image = _unfilter_rows(pixels, filters)
    return image[:, :, 0] if channels == 1 else image


def _chunks(data: bytes) -> tuple[bytes | None, bytes]:
    """(IHDR payload, the IDAT payloads joined), or (None, b"") for a truncated file, a bad CRC or a
    transparency chunk."""
    header, idat, position = None, [], len(SIGNATURE)
    while position + 12 <= len(data):
        length, kind = struct.unpack(">I4s", data[position:position + 8])
        end = position + 12 + length
        if end > len(data):
            return None, b""
        payload = data[position + 8:end - 4]
        if zlib.crc32(kind + payload) != struct.unpack(">I", data[end - 4:end])[0]:
            return None, b""
        if kind == b"IHDR":
            header = payload if length == 13 else None
        elif kind == b"tRNS":  # a transparent colour: OpenCV adds an alpha channel for it
            return None, b""
        elif kind == b"IDAT":
            idat.append(payload)
        elif kind == b"IEND":
            return header, b"".join(idat)
        position = end
    return None, b""  # no IEND: truncated


def _unfilter_rows(pixels: np.ndarray, filters: np.ndarray) -> np.ndarray:
    """Rows filtered None, Sub or Up, undone one row at a time (Up needs the row above, already undone)."""
    image = np.empty_like(pixels)
    previous = np.zeros_like(pixels[0])
    for y, kind in enumerate(filters.tolist()):
        if kind == _SUB:
            np.cumsum(pixels[y], axis=0, dtype=np.uint8, out=image[y])
        elif kind == _UP:
            np.add(pixels[y], previous, out=image[y])  # uint8 addition wraps modulo 256, as the filter does
        else:
            image[y] = pixels[y]
        previous = image[y]
    return image
