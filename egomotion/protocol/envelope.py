"""The binary envelope every v1 message travels in: a JSON header followed by raw blobs.

```
offset  size  field
0       4     magic  b"EGMO"
4       2     protocol version, uint16 little-endian (1)
6       2     reserved, 0
8       4     header length H, uint32 little-endian
12      H     header: UTF-8 JSON object; header["blobs"] = [{"name", "size", "crc32"}, ...]
12+H    ...   the blobs, concatenated in the order of header["blobs"]
```

The total length must be exactly ``12 + H + sum(size)``. Each blob carries a CRC32 (zlib) so that a
flipped byte is reported as ``corrupt`` rather than decoded into a wrong image. No pickle anywhere:
the header is JSON, the blobs are PNG/JPEG/raw pixels or zlib-compressed arrays.
"""
from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass

from .errors import ProtocolError

MAGIC = b"EGMO"
VERSION = 1
PREFIX = struct.Struct("<4sHHI")
MAX_HEADER_BYTES = 64 * 1024  # a header is ~1 KB; anything bigger is not ours


@dataclass
class Envelope:
    """A decoded envelope: the JSON header (without ``blobs``) and the named blobs."""

    header: dict
    blobs: dict[str, bytes]


def pack(header: dict, blobs: dict[str, bytes] | None = None) -> bytes:
    """Serialise ``header`` (JSON-able, deterministic key order) and ``blobs`` into one message."""
    blobs = blobs or {}
    table = [{"name": name, "size": len(data), "crc32": zlib.crc32(data)} for name, data in blobs.items()]
    body = dict(header)
    body["blobs"] = table
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")
    if len(text) > MAX_HEADER_BYTES:
        raise ProtocolError("oversized", f"header is {len(text)} bytes (limit {MAX_HEADER_BYTES})")
    return b"".join([PREFIX.pack(MAGIC, VERSION, 0, len(text)), text, *blobs.values()])


def unpack_header(payload: bytes | memoryview) -> tuple[dict, int]:
    """Parse the prefix and JSON header only; returns (header with ``blobs`` table, offset of the first blob).

    Cheap (no blob is touched): the worker uses it to name skipped frames.
    """
    view = memoryview(payload)
    if len(view) == 0:
        raise ProtocolError("malformed", "empty message")
    if len(view) < PREFIX.size:
        if bytes(view[:4]) != MAGIC[: len(view)]:
            raise ProtocolError("malformed", f"not a protocol v1 message ({len(view)} bytes, no 'EGMO' magic)")
        raise ProtocolError("truncated", f"message is {len(view)} bytes, shorter than the {PREFIX.size}-byte prefix")
    magic, version, _reserved, header_len = PREFIX.unpack_from(view, 0)
    if magic != MAGIC:
        raise ProtocolError("malformed", f"not a protocol v1 message (magic {bytes(magic)!r}, expected {MAGIC!r})")
    if version != VERSION:
        raise ProtocolError("unsupported_version", f"protocol version {version}, this worker speaks {VERSION}")
    if header_len > MAX_HEADER_BYTES:
        raise ProtocolError("malformed", f"header length {header_len} exceeds {MAX_HEADER_BYTES} bytes")
    end = PREFIX.size + header_len
    if len(view) < end:
        raise ProtocolError("truncated", f"message is {len(view)} bytes but its header alone needs {end}")
    try:
        header = json.loads(bytes(view[PREFIX.size:end]).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError("malformed", f"header is not valid UTF-8 JSON ({exc})") from None
    except RecursionError:
        raise ProtocolError("malformed", "header nests arrays or objects deeper than the JSON parser allows") from None
    if not isinstance(header, dict):
        raise ProtocolError("malformed", "header is not a JSON object")
    table = header.get("blobs", [])
    if not isinstance(table, list) or not all(
        isinstance(b, dict) and isinstance(b.get("name"), str) and isinstance(b.get("size"), int)
        and b["size"] >= 0 and isinstance(b.get("crc32"), int) for b in table
    ):
        raise ProtocolError("malformed", "header 'blobs' must be a list of {name, size, crc32}")
    if header.get("version") != VERSION:
        raise ProtocolError("unsupported_version", f"header version {header.get('version')!r}, expected {VERSION}")
    return header, end


def header_prefix(payload: bytes) -> bytes:
    """The prefix and header bytes of a message (enough for ``unpack_header``), without its blobs.

    Lets a worker keep only a few hundred bytes of a frame it must report as skipped or oversized.
    """
    if len(payload) < PREFIX.size:
        return bytes(payload)
    header_len = min(PREFIX.unpack_from(payload, 0)[3], MAX_HEADER_BYTES + 1)
    return bytes(payload[:PREFIX.size + header_len])


def unpack(payload: bytes | memoryview) -> Envelope:
    """Decode a whole message, checking its length and every blob's CRC32."""
    header, offset = unpack_header(payload)
    view = memoryview(payload)
    table = header.pop("blobs", [])
    expected = offset + sum(b["size"] for b in table)
    if len(view) < expected:
        raise ProtocolError("truncated", f"message is {len(view)} bytes, its header declares {expected} "
                                         f"({expected - len(view)} missing)")
    if len(view) > expected:
        raise ProtocolError("malformed", f"message has {len(view) - expected} trailing bytes after the declared blobs")
    blobs: dict[str, bytes] = {}
    for entry in table:
        data = bytes(view[offset:offset + entry["size"]])
        offset += entry["size"]
        if zlib.crc32(data) != entry["crc32"]:
            raise ProtocolError("corrupt", f"blob '{entry['name']}' fails its CRC32 check (data damaged in transit?)")
        if entry["name"] in blobs:
            raise ProtocolError("malformed", f"blob '{entry['name']}' appears twice")
        blobs[entry["name"]] = data
    return Envelope(header, blobs)
