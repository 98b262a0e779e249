"""Request bodies read with a bound: past the limit a 413 naming the field, a body that stalls a 408."""
from __future__ import annotations

import asyncio

from fastapi import Request

from ..errors import ProblemError

MAX_JSON_BODY = 1024 * 1024
_DRAIN_EXTRA = 64 * 1024 * 1024  # past the limit, read (and drop) this much so the client sees the 413


def _too_large(limit: int, field: str, close: bool = False) -> ProblemError:
    return ProblemError(413, f"request body is larger than the limit of {limit} bytes", field=field,
                        slug="upload-too-large", limit_bytes=limit, headers={"Connection": "close"} if close else None)


def limited_request(request: Request, limit: int, field: str, read_timeout_s: float) -> Request:
    """The request with its body counted: past ``limit`` bytes it answers 413 naming ``field``; a body that stalls
    for ``read_timeout_s`` between chunks is a 408.

    A declared ``Content-Length`` past the limit by more than what is drained for the client's sake is refused
    at once, nothing read, and the connection closed: a client announcing 10^11 bytes is not waited for."""
    declared = request.headers.get("content-length", "")
    over = declared.isdigit() and int(declared) > limit
    if over and int(declared) > limit + _DRAIN_EXTRA:
        raise _too_large(limit, field, close=True)
    received = 0

    async def next_message():
        try:
            return await asyncio.wait_for(request.receive(), read_timeout_s)
        except asyncio.TimeoutError:
            raise ProblemError(408, f"the request body stalled: nothing received for {read_timeout_s:g} s "
                                    f"(request_read_timeout_s)", field=field, slug="request-timeout",
                               headers={"Connection": "close"}) from None

    async def drain_then_refuse() -> None:
        drained = 0
        while drained < _DRAIN_EXTRA:
            message = await next_message()
            drained += len(message.get("body", b""))
            if message["type"] != "http.request" or not message.get("more_body", False):
                break
        raise _too_large(limit, field)

    async def receive():
        nonlocal received
        if over:
            await drain_then_refuse()
        message = await next_message()
        if message["type"] == "http.request":
            received += len(message.get("body", b""))
            if received > limit:
                if message.get("more_body", False):
                    await drain_then_refuse()
                raise _too_large(limit, field)
        return message

    return Request(request.scope, receive)
