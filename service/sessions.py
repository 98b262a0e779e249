"""Dashboard sign-ins: server-side sessions behind an HttpOnly, SameSite=Strict cookie, and their CSRF tokens.

Browsers cannot put a Bearer header on ``<img>`` or ``EventSource``, so a signed-in browser carries a random
session token in a cookie instead. The database keeps only the token's SHA-256 (a stolen database opens no
session), the owner digest of the API key that signed in (the one ``Principal.owner`` jobs are filed under,
never the key), the session's CSRF token and its expiry. Signing out deletes the row, so a copied cookie dies
with it. A session is re-checked against the configured keys on every request: a key taken out of the
configuration ends its sessions, and whether it is an admin key is always the configuration's answer.
"""
from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import DateTime, String, delete
from sqlalchemy.engine import Engine
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, sessionmaker

from .errors import ProblemError
from .security import KeyRing, Principal
from .store import as_utc, utcnow

SESSION_COOKIE = "egomotion_session"
CSRF_HEADER = "X-CSRF-Token"
CSRF_FIELD = "csrf_token"  # the hidden field of the dashboard's own forms (sign-in, sign-out)
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


class _Base(DeclarativeBase):
    pass


class SessionRecord(_Base):
    """One signed-in browser."""

    __tablename__ = "dashboard_sessions"

    token_digest: Mapped[str] = mapped_column(String(64), primary_key=True)
    owner: Mapped[str] = mapped_column(String(64), index=True)
    csrf: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    expires_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), index=True)


@dataclass(frozen=True)
class Session:
    """A live session: who it is and the CSRF token its pages send back."""

    principal: Principal
    csrf: str
    expires_at: datetime


def _digest(token: str) -> str:
    return hashlib.sha256(b"egomotion-session:" + token.encode()).hexdigest()


def tokens_match(given: str | None, expected: str) -> bool:
    """Constant-time comparison of a submitted token with the expected one (a missing one never matches)."""
    return bool(given) and hmac.compare_digest(given.encode(), expected.encode())


class SessionStore:
    """The ``dashboard_sessions`` table, in the job store's database."""

    def __init__(self, engine: Engine, ttl_s: float) -> None:
        self.ttl_s = ttl_s
        _Base.metadata.create_all(engine)
        self._session = sessionmaker(engine, expire_on_commit=False)

    def create(self, owner: str) -> tuple[str, SessionRecord]:
        """A new session for ``owner``: the cookie token (returned once, stored only as a digest) and its row."""
        token = secrets.token_urlsafe(32)
        now = utcnow()
        record = SessionRecord(token_digest=_digest(token), owner=owner, csrf=secrets.token_urlsafe(32),
                               created_at=now, expires_at=now + timedelta(seconds=self.ttl_s))
        with self._session() as s, s.begin():
            s.query(SessionRecord).filter(SessionRecord.expires_at < now).delete()  # sweep on sign-in
            s.add(record)
        return token, record

    def get(self, token: str) -> SessionRecord | None:
        """The unexpired session of a cookie token, else None."""
        if not token or len(token) > 128:
            return None
        with self._session() as s:
            record = s.get(SessionRecord, _digest(token))
        if record is None or as_utc(record.expires_at) <= utcnow():
            return None
        return record

    def delete(self, token: str) -> None:
        with self._session() as s, s.begin():
            s.execute(delete(SessionRecord).where(SessionRecord.token_digest == _digest(token)))


def current_session(cookie: str | None, sessions: SessionStore, keys: KeyRing) -> Session | None:
    """The session a cookie opens, or None (no cookie, unknown, expired, or its key is no longer configured)."""
    record = sessions.get(cookie) if cookie else None
    if record is None:
        return None
    principal = keys.principal_of(record.owner)
    if principal is None:
        return None
    return Session(principal, record.csrf, as_utc(record.expires_at))


def cookie_principal(method: str, cookie: str, csrf_header: str | None, sessions: SessionStore,
                     keys: KeyRing) -> Principal:
    """The caller of an API request authenticated by the session cookie; 401 when the session is not valid,
    403 when a state-changing request lacks the session's CSRF token (``X-CSRF-Token``)."""
    session = current_session(cookie, sessions, keys)
    if session is None:
        raise ProblemError(401, "the dashboard session has expired or was signed out: sign in again at /ui/login",
                           field="Cookie", slug="session-expired")
    if method.upper() not in SAFE_METHODS and not tokens_match(csrf_header, session.csrf):
        detail = ("a state-changing request from a dashboard session needs the X-CSRF-Token header"
                  if not csrf_header else "the X-CSRF-Token header does not match this session")
        raise ProblemError(403, detail, field=CSRF_HEADER, slug="csrf-token-missing" if not csrf_header
                           else "csrf-token-invalid")
    return session.principal
