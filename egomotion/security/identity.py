"""A worker's identity is its certificate: which worker ids a worker certificate may use, and the certificate a zenoh
client configuration presents.

A worker certificate with common name ``NAME`` may use the worker id ``NAME`` (one worker on that certificate) or
``INSTANCE.NAME`` (replicas sharing it, ``INSTANCE`` one key chunk's characters). The secure router lets it declare
those worker tokens and publish in those workers' key spaces only (``egomotion.security.acl``), so a result's key
says which certificate sent it, and the SDK takes the owner's results from the owner's key space only.
"""
from __future__ import annotations

import base64
import re
from pathlib import Path

from ..protocol import keys


class WorkerIdentityError(ValueError):
    """A worker id its certificate may not use, or a certificate that cannot be read."""


def worker_key_spaces(name: str) -> list[str]:
    """The key expressions of everything the workers of certificate ``name`` publish or declare (their tokens,
    status and results): ``egomotion/v1/workers/NAME/**`` and ``egomotion/v1/workers/$*.NAME/**``."""
    keys.check_id(name, "worker certificate name")
    return [f"{keys.worker_space(name)}/**", f"{keys.worker_space('$*.' + name)}/**"]


def may_use(worker_id: str, name: str) -> bool:
    """True when a worker with certificate ``name`` may use ``worker_id`` (``NAME`` or ``INSTANCE.NAME``)."""
    return worker_id == name or (worker_id.endswith("." + name) and keys.is_valid_id(worker_id))


def worker_id_for(name: str, instance: str) -> str:
    """``INSTANCE.NAME`` within the 64 characters of an id (the instance cut short), or ``NAME`` when no room."""
    room = 64 - len(name) - 1
    instance = instance[:max(room, 0)].rstrip(".")
    return f"{instance}.{name}" if instance else name


def _tlv(der: bytes, at: int) -> tuple[int, int, int]:
    """(tag, start, end) of the DER element at ``at``."""
    tag, length, at = der[at], der[at + 1], at + 2
    if length & 0x80:
        count = length & 0x7F
        length, at = int.from_bytes(der[at:at + count], "big"), at + count
    return tag, at, at + length


def _children(der: bytes, start: int, end: int) -> list[tuple[int, int, int]]:
    out, at = [], start
    while at < end:
        out.append(_tlv(der, at))
        at = out[-1][2]
    return out


_COMMON_NAME_OID = b"\x55\x04\x03"  # 2.5.4.3


def certificate_common_name(pem_path: str | Path) -> str:
    """The subject common name of the first certificate in a PEM file."""
    return _common_name(Path(pem_path).read_text(errors="replace"), str(pem_path))


def _common_name(text: str, pem_path: str) -> str:
    found = re.search(r"-----BEGIN CERTIFICATE-----(.+?)-----END CERTIFICATE-----", text, re.S)
    if found is None:
        raise WorkerIdentityError(f"{pem_path} holds no PEM certificate")
    try:
        der = base64.b64decode("".join(found.group(1).split()))
        _, start, end = _tlv(der, 0)  # Certificate
        _, start, end = _tlv(der, start)  # TBSCertificate
        fields = _children(der, start, end)
        if fields[0][0] == 0xA0:  # [0] version
            fields = fields[1:]
        _, start, end = fields[4]  # serial, signature, issuer, validity, subject
        for _, set_start, set_end in _children(der, start, end):
            for _, start, end in _children(der, set_start, set_end):
                (_, oid_start, oid_end), (_, value_start, value_end) = _children(der, start, end)[:2]
                if der[oid_start:oid_end] == _COMMON_NAME_OID:
                    return der[value_start:value_end].decode("utf-8")
    except (ValueError, IndexError) as exc:
        raise WorkerIdentityError(f"{pem_path}: not a readable X.509 certificate ({exc})") from None
    raise WorkerIdentityError(f"{pem_path}: the certificate's subject has no common name")


def client_certificate_name(config_file: str | Path) -> str | None:
    """The common name of the certificate a zenoh client configuration connects with (None: it shows none, or the
    file is not a readable zenoh configuration, which opening the session then reports)."""
    import json

    import zenoh

    try:
        config = zenoh.Config.from_file(str(config_file))
    except Exception:  # zenoh's own error type; the session's opening names the problem
        return None
    path = json.loads(config.get_json("transport/link/tls/connect_certificate"))
    if path:
        return certificate_common_name(path)
    inline = json.loads(config.get_json("transport/link/tls/connect_certificate_base64"))
    if inline:
        return _common_name(base64.b64decode(inline).decode("utf-8", errors="replace"), "connect_certificate_base64")
    return None


def checked_worker_id(worker_id: str | None, certificate: str | None, instance: str) -> str:
    """The id a worker serves under: ``worker_id`` if given (checked against its ``certificate``'s name, when it
    connects with one), else ``INSTANCE.NAME`` with a certificate and ``instance`` without."""
    if certificate is None:
        return worker_id or instance
    if worker_id is None:
        return worker_id_for(certificate, instance)
    if not may_use(worker_id, certificate):
        raise WorkerIdentityError(
            f"worker id {worker_id!r} is not one of certificate {certificate!r}: the router lets this worker publish "
            f"only as {certificate!r} or '<instance>.{certificate}' (leave the worker id unset for one of those)")
    return worker_id
