"""The SDK's timeouts fire while no worker is up; a worker restarted mid-stream resumes serving (gap reported)."""
from __future__ import annotations

import asyncio
import time

import pytest

from clients.stream import NoWorkerError, ResultSubscriber, ResultTimeout, VehicleClient
from egomotion.data.kitti import open_kitti_sequence
from egomotion.images import resize
from egomotion.settings.streaming import StreamSettings
from egomotion.transport import TransportError, open_session, start_router
from stream_support import WorkerProcess, free_endpoint

SIZE = (448, 128)


def test_no_router_is_a_clear_error():
    endpoint = free_endpoint()  # nobody listens there
    with pytest.raises(TransportError, match=f"connect {endpoint}"):
        open_session(StreamSettings(zenoh_connect=[endpoint]))


def test_timeouts_without_worker_then_restart_resumes(sample_root):
    endpoint = free_endpoint()
    sequence = open_kitti_sequence(sample_root, "06").truncated(7)
    frames = [(resize(f.left, *SIZE), resize(f.right, *SIZE)) for f in (sequence.frame(i) for i in range(7))]
    settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=60)
    with start_router(endpoint):
        with VehicleClient("car-restart", sequence.camera.scaled(*SIZE), settings) as client:
            # no worker at all: every wait gives up at its timeout with a message saying why
            started = time.monotonic()
            with pytest.raises(NoWorkerError, match="no worker serves vehicle 'car-restart'"):
                client.wait_for_worker(timeout=0.5)
            with pytest.raises(ResultTimeout, match="no worker serves this vehicle now"):
                client.request(*frames[0], timeout=0.5)
            with pytest.raises(ResultTimeout):
                client.results.get(timeout=0.3)

            async def first_result():
                async for result in client.results.stream(timeout=0.3):
                    return result

            with pytest.raises(ResultTimeout, match="within 0.3 s"):
                asyncio.run(first_result())
            assert time.monotonic() - started < 10

            first = WorkerProcess(endpoint, "w-first")
            try:
                client.wait_for_worker(timeout=90)
                served = [client.request(*frames[i], timeout=60) for i in (1, 2, 3)]
                assert [r.status for r in served] == ["no_estimate", "ok", "ok"]
                assert served[0].reset  # seq 0 was never answered: this worker starts the pairing at seq 1
            finally:
                first.kill()
            # the worker is gone: the next frame gets no answer, and the SDK says nobody is serving
            with pytest.raises(ResultTimeout, match="no worker serves this vehicle now"):
                client.request(*frames[4], timeout=1.0)

            second = WorkerProcess(endpoint, "w-second")
            try:
                client.wait_for_worker(timeout=90)
                resumed = client.request(*frames[5], timeout=60)
                assert resumed.header.worker_id == "w-second" and resumed.seq == 5
                assert resumed.reset and resumed.header.reset_reason.startswith("new owner")
                assert "started while the vehicle was streaming" in resumed.header.reset_reason
                after = client.request(*frames[6], timeout=60)
                assert after.status == "ok" and after.header.prev_seq == 5 and not after.reset
            finally:
                second.stop()


def test_async_publisher_and_iterator(sample_root):
    """asend + ``async for`` over a result subscriber, with an in-process worker."""
    from egomotion.settings.streaming import WorkerSettings
    from worker.worker import Worker

    endpoint = free_endpoint()
    sequence = open_kitti_sequence(sample_root, "06").truncated(3)
    frames = [(resize(f.left, *SIZE), resize(f.right, *SIZE)) for f in (sequence.frame(i) for i in range(3))]
    settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=60)
    with start_router(endpoint), Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-async",
                                                       hypotheses=30, linear_only=True)):
        with VehicleClient("car-async", sequence.camera.scaled(*SIZE), settings) as client, \
                ResultSubscriber("*", settings) as everyone:
            client.wait_for_worker(10)

            async def drive():
                statuses = []
                stream = everyone.stream(timeout=60)
                for left, right in frames:
                    await client.asend(left, right)
                    result = await anext(stream)
                    statuses.append((result.vehicle_id, result.seq, result.status))
                await stream.aclose()
                return statuses

            assert asyncio.run(drive()) == [("car-async", 0, "no_estimate"), ("car-async", 1, "ok"),
                                            ("car-async", 2, "ok")]
