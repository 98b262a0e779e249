"""The zenoh configurations of a secure deployment: a router with mutual TLS and the fleet's ACL, and the clients'.

The router listens on TLS only and asks every client for a certificate of the deployment's CA (``enable_mtls``);
the ACL (``acl.fleet_acl``) then decides by the certificate's common name. Clients check the router's certificate
against the same CA and the name they connect to (``verify_name_on_connect``). Both use the sizes and the lease of
the plain deployment (docs/streaming.md), so frames travel the same way.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..settings import ZenohSettings
from ..settings.streaming import StreamingZenohSettings


@dataclass(frozen=True)
class TlsFiles:
    """PEM files as the process that reads the config sees them (e.g. the paths mounted in a container)."""

    ca: str
    certificate: str
    private_key: str


def _link(tls: dict) -> dict:
    defaults = ZenohSettings()
    lease = StreamingZenohSettings.model_fields["zenoh_lease_ms"].default
    return {"tls": tls, "tx": {"lease": lease, "keep_alive": 4},
            "rx": {"buffer_size": defaults.zenoh_rx_buffer_size, "max_message_size": defaults.zenoh_max_message_size}}


def router_config(tls: TlsFiles, acl: dict, listen: list[str] | None = None, rest_port: str | None = None,
                  peers: list[str] | None = None) -> dict:
    """A zenohd / ``egomotion router --zenoh-config`` configuration: TLS-only listeners, mTLS, the ACL.

    ``rest_port`` (e.g. ``"127.0.0.1:8000"``) adds zenohd's REST plugin for a container health check; keep it on
    loopback: it is plain HTTP, not behind the TLS listener and its client certificates. ``peers``: the ``tls/``
    endpoints of other routers of the deployment this one connects to, showing its own certificate and checking
    theirs (name and CA), as clients do.
    """
    listen, peers = listen or ["tls/0.0.0.0:7447"], peers or []
    if any(not endpoint.startswith("tls/") for endpoint in [*listen, *peers]):
        raise ValueError(f"a secure router listens on and connects to tls/ endpoints only, not {[*listen, *peers]}")
    link_tls = {"root_ca_certificate": tls.ca, "listen_certificate": tls.certificate,
                "listen_private_key": tls.private_key, "enable_mtls": True}
    if peers:
        link_tls.update(connect_certificate=tls.certificate, connect_private_key=tls.private_key,
                        verify_name_on_connect=True)
    config = {
        "mode": "router",
        "listen": {"endpoints": listen},
        "connect": {"endpoints": peers},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "transport": {"link": _link(link_tls)},
        "adminspace": {"enabled": True, "permissions": {"read": True, "write": False}},
        "access_control": acl,
    }
    if rest_port is not None:
        config["plugins"] = {"rest": {"http_port": rest_port}}
    return config


def client_config(tls: TlsFiles) -> dict:
    """A worker's or a vehicle's configuration (``EGOMOTION_ZENOH_CONFIG_FILE``); the router endpoint comes from
    ``EGOMOTION_ZENOH_CONNECT`` (``tls/<router name>:7447``: the name must be in the router's certificate)."""
    return {
        "mode": "client",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": _link({"root_ca_certificate": tls.ca, "connect_certificate": tls.certificate,
                                     "connect_private_key": tls.private_key, "enable_mtls": True,
                                     "verify_name_on_connect": True})},
    }


def write_config(path: Path, config: dict, comment: str) -> Path:
    """Write ``config`` as a JSON5 file (plain JSON with a comment header), readable by zenohd and zenoh-python."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = "".join(f"// {line}\n" for line in comment.splitlines())
    path.write_text(lines + json.dumps(config, indent=2) + "\n")
    return path
