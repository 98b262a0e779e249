"""A worker bounds what a flood of vehicles can make it hold: at most ``max_vehicles`` served (subscribers, inboxes)."""
from __future__ import annotations

import pytest

from clients.stream import FramePublisher, NoWorkerError, list_workers
from egomotion.camera import Camera
from egomotion.settings.streaming import StreamSettings, WorkerSettings
from egomotion.transport import open_session, start_router
from stream_support import free_endpoint, wait_until
from worker.worker import Worker

CAMERA = Camera(fx=90.5, fy=90.5, cx=23.5, cy=15.75, baseline=0.54, width=48, height=32)


def test_a_worker_serves_at_most_max_vehicles_and_names_the_refused_ones():
    endpoint = free_endpoint()
    settings = StreamSettings(zenoh_connect=[endpoint])
    # answer_refused off: the refused vehicle has no subscriber at all (test_stream_overload.py: answered refused)
    with start_router(endpoint), Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-cap", max_vehicles=2,
                                                       hypotheses=30, linear_only=True,
                                                       answer_refused=False)) as worker:
        session = open_session(settings)
        vehicles = [FramePublisher(f"car-{i}", CAMERA, settings, session=session) for i in range(3)]
        try:
            wait_until(lambda: len(worker.status()["owned_vehicles"]) == 2 and worker.status()["refused_vehicles"],
                       10, "two vehicles served, one refused")
            status = list_workers(session, timeout=5.0)[0]
            assert status["max_vehicles"] == 2 and status["stats"]["vehicles_refused"] == 1
            served, refused = set(status["owned_vehicles"]), set(status["refused_vehicles"])
            assert served | refused == {"car-0", "car-1", "car-2"} and not served & refused
            by_id = {v.vehicle_id: v for v in vehicles}
            for vehicle in served:
                by_id[vehicle].wait_for_worker(5)
            with pytest.raises(NoWorkerError):
                by_id[refused.pop()].wait_for_worker(0.5)
            # a served vehicle leaving frees its place: the refused one is served then
            gone = sorted(served)[0]
            by_id.pop(gone).close()
            wait_until(lambda: worker.status()["refused_vehicles"] == [], 10, "the refused vehicle to be served")
            assert set(worker.status()["owned_vehicles"]) == set(by_id)  # in the same update
            for vehicle in by_id.values():
                vehicle.wait_for_worker(5)
        finally:
            for vehicle in vehicles:
                vehicle.close()
            session.close()
