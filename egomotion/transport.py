"""Opening zenoh sessions from settings, and the embedded router.

Every streaming component (router, worker, SDK, service) gets its session here, so that endpoints,
scouting, buffer sizes and the lease are set the same way everywhere (docs/streaming.md, "zenoh settings").
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Iterable

from .settings import ZenohSettings

log = logging.getLogger(__name__)


class TransportError(ConnectionError):
    """A zenoh session could not be opened (bad endpoint, no router reachable, bad config file)."""


def _insert(config: Any, key: str, value: Any) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except Exception as exc:  # zenoh raises ZError with its own text
        raise TransportError(f"zenoh config {key} = {value!r} rejected: {exc}") from None


def zenoh_config(settings: ZenohSettings):
    """A ``zenoh.Config`` from settings.

    Without ``zenoh_config_file`` every setting is applied. With one, the file is read first and only the
    settings given explicitly (config file, environment, flags) override it, so that a deployment's zenohd-style
    config is not silently replaced by defaults.
    """
    import zenoh

    explicit = settings.model_fields_set
    if settings.zenoh_config_file is not None:
        path = settings.zenoh_config_file
        if not path.is_file():
            raise TransportError(f"zenoh config file not found: {path}")
        try:
            config = zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise TransportError(f"zenoh config file {path}: {exc}") from None

        def wanted(name: str) -> bool:
            return name in explicit
    else:
        config = zenoh.Config()

        def wanted(name: str) -> bool:
            return True

    if wanted("zenoh_mode"):
        _insert(config, "mode", settings.zenoh_mode)
    if wanted("zenoh_connect") and (settings.zenoh_connect or "zenoh_connect" in explicit):
        _insert(config, "connect/endpoints", list(settings.zenoh_connect))
    if wanted("zenoh_listen") and (settings.zenoh_listen or "zenoh_listen" in explicit):
        _insert(config, "listen/endpoints", list(settings.zenoh_listen))
    if wanted("zenoh_multicast_scouting"):
        _insert(config, "scouting/multicast/enabled", bool(settings.zenoh_multicast_scouting))
    # A 1226x370 stereo pair is ~0.6 MB as PNG, 0.9 MB raw, 1.4 MB for colour: zenoh fragments it into
    # batches; the receiver reassembles up to max_message_size, reading through an rx buffer of buffer_size.
    if wanted("zenoh_rx_buffer_size"):
        _insert(config, "transport/link/rx/buffer_size", int(settings.zenoh_rx_buffer_size))
    if wanted("zenoh_max_message_size"):
        _insert(config, "transport/link/rx/max_message_size", int(settings.zenoh_max_message_size))
    lease = getattr(settings, "zenoh_lease_ms", None)
    if lease is not None and wanted("zenoh_lease_ms"):
        _insert(config, "transport/link/tx/lease", int(lease))
    return config


def _describe(settings: ZenohSettings) -> str:
    parts = [f"mode {settings.zenoh_mode}"]
    if settings.zenoh_connect:
        parts.append(f"connect {', '.join(settings.zenoh_connect)}")
    if settings.zenoh_listen:
        parts.append(f"listen {', '.join(settings.zenoh_listen)}")
    if settings.zenoh_config_file:
        parts.append(f"config {settings.zenoh_config_file}")
    return ", ".join(parts)


def open_session(settings: ZenohSettings, wait_s: float | None = None, access_control: dict | None = None):
    """Open a zenoh session; retries for ``wait_s`` (default: ``settings.connect_wait_s`` or 0) while no
    router is reachable, then raises ``TransportError`` naming the endpoints. ``access_control``: a zenoh
    ``access_control`` section to add to the configuration."""
    import zenoh

    wait = float(getattr(settings, "connect_wait_s", 0.0) if wait_s is None else wait_s)
    deadline = time.monotonic() + wait
    attempt = 0
    while True:
        attempt += 1
        config = zenoh_config(settings)  # a bad setting raises TransportError at once, no retry
        if access_control is not None:
            _insert(config, "access_control", access_control)
        try:
            return zenoh.open(config)
        except Exception as exc:
            if time.monotonic() >= deadline:
                raise TransportError(f"could not open a zenoh session ({_describe(settings)}) after {attempt} "
                                     f"attempt(s): {str(exc).split(' at /')[0]}") from None
            if attempt == 1:
                log.info("zenoh not reachable (%s); retrying for up to %.0f s", _describe(settings), wait)
            time.sleep(min(0.5, max(0.0, deadline - time.monotonic())))


@dataclass
class RouterHandle:
    """A running embedded router; ``close()`` stops it (idempotent). Usable as a context manager."""

    session: Any
    listen: list[str]
    _closed: bool = field(default=False, repr=False)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.session.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "RouterHandle":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_router(listen: str | Iterable[str] | None = None, settings: ZenohSettings | None = None,
                 access_control: dict | None = None) -> RouterHandle:
    """Start a zenoh router in this process (``mode: router``) listening on ``listen``.

    ``listen`` (one endpoint or several) overrides ``settings.zenoh_listen``; the default is
    ``tcp/127.0.0.1:7447``. ``access_control``: a zenoh ``access_control`` section to enforce (e.g.
    ``egomotion.security.acl.embedded_acl()``). Raises ``TransportError`` if the endpoint is taken or invalid.
    """
    from .settings.streaming import RouterSettings

    base = settings if settings is not None else RouterSettings()
    updates: dict[str, Any] = {"zenoh_mode": "router"}
    if listen is not None:
        updates["zenoh_listen"] = [listen] if isinstance(listen, str) else list(listen)
    router_settings = base.model_copy(update=updates)  # the updated fields count as explicit
    session = open_session(router_settings, wait_s=0.0, access_control=access_control)
    log.info("zenoh router listening on %s", ", ".join(router_settings.zenoh_listen))
    return RouterHandle(session, list(router_settings.zenoh_listen))
