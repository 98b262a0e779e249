"""The worker's status (served on zenoh) names the device it resolved, not the setting's ``auto``."""
from __future__ import annotations

import torch

from clients.stream import list_workers
from egomotion.settings.streaming import StreamSettings, WorkerSettings
from egomotion.transport import open_session, start_router
from stream_support import free_endpoint
from worker.worker import Worker


def test_status_reports_the_resolved_device_for_auto():
    endpoint = free_endpoint()
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    with start_router(endpoint), Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-auto",
                                                       device="auto", hypotheses=30, linear_only=True)) as worker:
        session = open_session(StreamSettings(zenoh_connect=[endpoint]))
        try:
            statuses = list_workers(session, timeout=5.0)
        finally:
            session.close()
    assert [s["worker_id"] for s in statuses] == ["w-auto"]
    assert statuses[0]["device"] == expected == worker.status()["device"]
