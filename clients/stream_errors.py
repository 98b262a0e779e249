"""The streaming SDK's errors: all are ``StreamError``; the two timeouts are ``TimeoutError`` too."""
from __future__ import annotations


class StreamError(RuntimeError):
    """Base of the streaming SDK's errors."""


class NoWorkerError(StreamError, TimeoutError):
    """No worker subscribed to the vehicle's frames within the timeout."""


class ResultTimeout(StreamError, TimeoutError):
    """No result arrived within the timeout."""
