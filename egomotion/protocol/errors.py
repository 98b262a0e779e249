"""The one exception of the wire protocol, with a machine-readable code, and the guard that keeps parsers to it."""
from __future__ import annotations

import functools
from typing import Any, Callable, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

# Codes carried in error results (``ResultHeader.error_code``); docs/protocol.md explains each.
ERROR_CODES = (
    "malformed",            # not a protocol v1 envelope, bad JSON, missing or invalid fields, a parser that failed
    "truncated",            # fewer bytes than the header declares
    "corrupt",              # a blob fails its CRC32, or an image/mask/depth does not decode
    "oversized",            # the message or an image exceeds the worker's limits
    "wrong_shape",          # image size differs from its declaration, the other image or the calibration
    "unsupported_version",  # a protocol version this code does not speak
    "bad_calibration",      # calibration values are invalid (non-positive focal length, baseline, ...)
    "unknown_calibration",  # ``camera_ref`` names a calibration this worker has not received inline
    "internal",             # the estimator or the worker failed on a valid frame (a bug: reported, serving continues)
)


class ProtocolError(ValueError):
    """A message violates protocol v1. ``code`` is one of ``ERROR_CODES``; the text names the problem."""

    def __init__(self, code: str, message: str) -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"unknown protocol error code {code!r}")
        super().__init__(f"{code}: {message}")
        self.code = code
        self.detail = message


def reported_as_malformed(what: str) -> Callable[[F], F]:
    """Decorate a parser of untrusted bytes: an error other than ``ProtocolError`` escaping it (``RecursionError``
    on a deeply nested header, ``MemoryError``, input nobody foresaw) becomes ``ProtocolError("malformed")`` naming
    it, so that the caller answers (or counts) that one message and goes on with the next."""

    def decorate(parse: F) -> F:
        @functools.wraps(parse)
        def guarded(*args: Any, **kwargs: Any) -> Any:
            try:
                return parse(*args, **kwargs)
            except ProtocolError:
                raise
            except Exception as exc:
                raise ProtocolError("malformed", f"{what} could not be parsed ({type(exc).__name__}: "
                                                 f"{str(exc)[:200]})") from None

        return guarded  # type: ignore[return-value]

    return decorate
