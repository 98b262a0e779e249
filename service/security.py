"""API keys: who is calling, and which jobs they may see.

A job belongs to the principal that made it; admin keys see every job. A key written ``NAME:KEY`` in the
configuration belongs to the principal ``NAME`` (jobs filed under ``@NAME``), so a user may hold several keys and
a key can be rotated (add the new one, remove the old) without orphaning that user's jobs; a bare key is its own
principal (jobs filed under its digest, never the key). A caller is a Bearer key, or a dashboard session cookie
opened with one (``service.sessions``): the same principal (``service.deps.require_principal``).
"""
from __future__ import annotations

import hashlib
import hmac
import re
from dataclasses import dataclass

from fastapi.security import HTTPBearer

from .errors import ProblemError

# Declares the scheme in OpenAPI (the lock in /docs); the check itself is ``authenticate``.
bearer_scheme = HTTPBearer(auto_error=False, description="an API key from EGOMOTION_API_KEYS")


@dataclass(frozen=True)
class Principal:
    """The caller: ``owner`` is the digest jobs are filed under."""

    owner: str
    admin: bool

    def may_see(self, job_owner: str) -> bool:
        return self.admin or hmac.compare_digest(self.owner, job_owner)


def key_digest(key: str) -> str:
    return hashlib.sha256(b"egomotion-api-key:" + key.encode()).hexdigest()[:32]


_NAMED_KEY = re.compile(r"([A-Za-z][A-Za-z0-9_.-]{0,62}):(.+)", re.DOTALL)


def parse_key(entry: str) -> tuple[str, str]:
    """A configured key -> ``(owner, secret)``: ``NAME:KEY`` is principal ``@NAME``'s key, a bare key is filed
    under its own digest."""
    named = _NAMED_KEY.fullmatch(entry)
    if named:
        return f"@{named.group(1)}", named.group(2)
    return key_digest(entry), entry


class KeyRing:
    """The accepted keys (by digest) and the principal each belongs to, compared in constant time."""

    def __init__(self, keys: dict[str, bool]) -> None:
        self._digests: dict[str, tuple[str, bool]] = {}  # key digest -> (owner, admin)
        for entry, admin in keys.items():
            if entry:
                owner, secret = parse_key(entry)
                self._digests[key_digest(secret)] = (owner, admin)

    def __len__(self) -> int:
        return len(self._digests)

    def principal_of(self, owner: str) -> Principal | None:
        """The principal ``owner`` (a dashboard session's) while one of its keys is still configured, else None;
        admin when one of its keys is an admin key."""
        found = None
        for known, admin in self._digests.values():
            if hmac.compare_digest(known, owner):
                found = Principal(owner=known, admin=admin or bool(found and found.admin))
        return found

    def authenticate(self, authorization: str | None) -> Principal:
        """The principal of an ``Authorization: Bearer KEY`` header; 401 problem otherwise."""
        challenge = {"WWW-Authenticate": 'Bearer realm="egomotion"'}
        if not authorization:
            raise ProblemError(401, "missing Authorization header: send 'Authorization: Bearer <API key>'",
                               field="Authorization", slug="missing-api-key", headers=challenge)
        scheme, _, key = authorization.partition(" ")
        if scheme.lower() != "bearer" or not key.strip():
            raise ProblemError(401, "the Authorization header must be 'Bearer <API key>'", field="Authorization",
                               slug="invalid-api-key", headers=challenge)
        digest = key_digest(key.strip())
        for known, (owner, admin) in self._digests.items():
            if hmac.compare_digest(known, digest):
                return Principal(owner=owner, admin=admin)
        raise ProblemError(401, "unknown API key", field="Authorization", slug="invalid-api-key",
                           headers={"WWW-Authenticate": 'Bearer realm="egomotion", error="invalid_token"'})

