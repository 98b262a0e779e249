"""The size a PNG or JPEG file declares in its header, read without decoding anything, so that a file lying about
its size is refused before it allocates (input frames, uploads, the wire protocol)."""
from __future__ import annotations

import struct

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR, read before decoding so that a lying file allocates nothing."""
    if len(data) < 24 or data[:8] != PNG_SIGNATURE or data[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", data[16:24])


# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic...): they carry the image size.
# C4 (DHT), C8 (JPG extension) and CC (DAC) share the range but are not frame headers.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_JPEG_NO_LENGTH = frozenset([0x01, *range(0xD0, 0xD8)])  # TEM and RSTn stand alone


def jpeg_size(data: bytes) -> tuple[int, int, int] | None:
    """(width, height, components) from a JPEG's frame header (SOFn), read before decoding so that a file
    larger than it declares allocates nothing; None when there is no frame header before the first scan."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return None
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in _JPEG_NO_LENGTH:
            pos += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image, or a scan before any frame header
            return None
        length = struct.unpack(">H", data[pos + 2:pos + 4])[0]
        if marker in _JPEG_SOF:
            if length < 8 or pos + 10 > len(data):
                return None
            height, width = struct.unpack(">HH", data[pos + 5:pos + 9])
            return width, height, data[pos + 9]
        pos += 2 + length
    return None


def declared_image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) as a PNG or JPEG file declares it in its header, without decoding anything; None for
    any other format (or a header that cannot be read)."""
    size = png_size(data)
    if size is None:
        info = jpeg_size(data)
        size = None if info is None else info[:2]
    return size
