"""``egomotion serve``: the API, an embedded zenoh router and a stream worker in one process."""
from __future__ import annotations

import socket
from pathlib import Path

import httpx

from service_harness import FAST, ServiceProcess, free_port, wait_job


def test_serve_runs_api_router_and_worker_together(tmp_path: Path) -> None:
    zenoh_port = free_port()
    service = ServiceProcess(tmp_path / "state", command=[
        "-m", "egomotion", "serve", "--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}"])
    service.start()
    try:
        ready = httpx.get(f"{service.url}/readyz", timeout=10).json()
        assert ready["ready"] and ready["checks"]["stream_worker"]["ok"]
        with socket.create_connection(("127.0.0.1", zenoh_port), timeout=5):
            pass  # the embedded router listens
        with service.client() as client:
            job = client.post("/v1/jobs", json={"path": "kitti", "sequence": "06",
                                                "options": {**FAST, "max_frames": 3}}).json()
            assert wait_job(client, job["id"])["state"] == "succeeded"
    finally:
        service.stop()
    log = service.log_tail(20000)
    assert "zenoh router listening" in log and "worker stopped" in log  # both shut down with the API
