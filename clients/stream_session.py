"""The zenoh session an SDK object works on: its own (opened from settings, closed with it) or one it is given."""
from __future__ import annotations

from typing import Any, Self

from egomotion.settings.streaming import StreamSettings


def stream_settings(settings: StreamSettings | None) -> StreamSettings:
    """``settings``, or the defaults (``EGOMOTION_*`` environment) when None."""
    return settings if settings is not None else StreamSettings()


class SessionOwner:
    """Opens a session from settings unless one is given; closes only what it opened. A context manager: leaving it
    calls ``close()``, which each SDK object defines (its own entities, then ``close_session``)."""

    def __init__(self, settings: StreamSettings, session: Any) -> None:
        from egomotion.transport import open_session

        self.settings = settings
        self._own_session = session is None
        self.session = open_session(settings) if session is None else session
        self._closed = False

    def close_session(self) -> None:
        """Close the session if this object opened it."""
        if self._own_session and not self.session.is_closed():
            self.session.close()

    def close(self) -> None:
        """Close what this object opened (subclasses undeclare their own entities first)."""
        self.close_session()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
