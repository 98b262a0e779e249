"""Where Foxglove's live WebSocket server listens: ``HOST:PORT`` as the flags and settings write it."""
from __future__ import annotations

DEFAULT_ADDRESS = "127.0.0.1:8765"  # Foxglove's own default port, on loopback only


class FoxgloveAddressError(ValueError):
    """An address that is not ``HOST:PORT`` with a port of 0-65535."""


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8765`` for IPv6; port 0 picks a free one) -> ``(host, port)``.

    Raises :class:`FoxgloveAddressError` naming what was given and what is expected."""
    value = text.strip()
    host, sep, port_text = value.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    expected = "HOST:PORT, e.g. 127.0.0.1:8765 or 0.0.0.0:8765"
    if not sep or not host:
        raise FoxgloveAddressError(f"Foxglove address {text!r} has no host and port: expected {expected}")
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise FoxgloveAddressError(f"Foxglove address {text!r}: port {port_text!r} is not a number 0-65535 "
                                   f"(expected {expected})")
    return host, int(port_text)
