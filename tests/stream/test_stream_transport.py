"""Sessions from settings: the router command, zenoh config files, and what overrides what."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading

import pytest
import zenoh

from egomotion.settings.streaming import StreamSettings
from egomotion.transport import TransportError, open_session, start_router, zenoh_config
from stream_support import REPO, free_endpoint, wait_until


def round_trip(endpoint_a: str, endpoint_b: str) -> bytes:
    """Publish from a session on one endpoint, receive on a session on another."""
    got: list[bytes] = []
    arrived = threading.Event()
    receiver = open_session(StreamSettings(zenoh_connect=[endpoint_b]))
    sender = open_session(StreamSettings(zenoh_connect=[endpoint_a]))
    try:
        sub = receiver.declare_subscriber("test/echo", lambda s: (got.append(s.payload.to_bytes()), arrived.set()))
        pub = sender.declare_publisher("test/echo", congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: pub.matching_status.matching, 10, "the subscriber to be visible")
        pub.put(b"x" * 1_500_000)  # a large frame's worth: fragmented and reassembled
        assert arrived.wait(10)
        sub.undeclare()
        return got[0]
    finally:
        sender.close()
        receiver.close()


def test_router_command_serves_clients_and_stops_on_sigterm():
    endpoint = free_endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "egomotion", "router", "--listen", endpoint], cwd=REPO,
                            env=dict(os.environ, PYTHONPATH=str(REPO)), stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        assert "zenoh router listening on" in line and endpoint in line, line
        assert len(round_trip(endpoint, endpoint)) == 1_500_000
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
        proc.stderr.close()


def test_two_routers_joined_by_connect():
    first, second = free_endpoint(), free_endpoint()
    with start_router(first), start_router(second, StreamSettings(zenoh_mode="router", zenoh_connect=[first])):
        assert len(round_trip(first, second)) == 1_500_000


def test_zenoh_config_file_is_applied_and_only_explicit_settings_override_it(tmp_path):
    endpoint = free_endpoint()
    config = tmp_path / "zenoh.json5"
    config.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                                  "scouting": {"multicast": {"enabled": False}}}))
    from_file = StreamSettings(zenoh_config_file=config)
    assert json.loads(zenoh_config(from_file).get_json("connect/endpoints")) == [endpoint]  # default did not win
    explicit = StreamSettings(zenoh_config_file=config, zenoh_connect=["tcp/127.0.0.1:1"])
    assert json.loads(zenoh_config(explicit).get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    with start_router(endpoint):
        open_session(from_file).close()
    with pytest.raises(TransportError, match="not found"):
        zenoh_config(StreamSettings(zenoh_config_file=tmp_path / "missing.json5"))
    with pytest.raises(TransportError, match="connect/endpoints"):
        zenoh_config(StreamSettings(zenoh_connect=["not-an-endpoint"]))


def test_router_port_in_use_is_a_clear_error():
    endpoint = free_endpoint()
    with start_router(endpoint):
        with pytest.raises(TransportError, match="Address already in use"):
            start_router(endpoint)


def test_large_frame_settings_reach_the_session_config():
    config = zenoh_config(StreamSettings(zenoh_rx_buffer_size=4 * 1024 * 1024, zenoh_lease_ms=2500))
    assert json.loads(config.get_json("transport/link/rx/buffer_size")) == 4 * 1024 * 1024
    assert json.loads(config.get_json("transport/link/rx/max_message_size")) == 64 * 1024 * 1024
    assert json.loads(config.get_json("transport/link/tx/lease")) == 2500
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("mode")) == "client"
