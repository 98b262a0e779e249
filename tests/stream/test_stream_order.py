"""Duplicate and reordered frames: a duplicate is dropped, a swapped pair is served in order without a reset, a frame
that comes after its turn is answered skipped; the worker counts both."""
from __future__ import annotations

import time

import pytest

from clients.stream import VehicleClient, list_workers
from egomotion.data.kitti import open_kitti_sequence
from egomotion.images import resize
from egomotion.settings.streaming import StreamSettings, WorkerSettings
from egomotion.transport import start_router
from stream_support import free_endpoint
from worker.reorder import Arrival, Reorder

SIZE = (448, 128)


def offer(order: Reorder, seq: int, at: float, print_: bytes | None = None, capture: float | None = None) -> str:
    return order.offer(Arrival(seq, at, seq), print_ or bytes([seq]), float(seq) if capture is None else capture)


def served(order: Reorder, now: float) -> list[int]:
    return [a.seq for a in order.release(now)[0]]


def test_reorder_serves_in_order_drops_duplicates_and_reports_late_frames():
    order = Reorder(window=8, wait_s=0.05)
    assert [offer(order, 0, 0.0), offer(order, 1, 0.0)] == ["accepted"] * 2
    assert served(order, 0.0) == [0, 1]
    assert offer(order, 3, 1.0) == "accepted"
    released, deadline = order.release(1.0)
    assert released == [] and deadline == pytest.approx(1.05)  # 3 waits for 2
    assert offer(order, 2, 1.01) == "accepted" and served(order, 1.01) == [2, 3]  # the hole filled in time
    assert offer(order, 3, 1.02) == "duplicate" and served(order, 1.02) == []
    assert offer(order, 5, 2.0) == "accepted" and served(order, 2.0) == []
    assert served(order, 2.06) == [5]  # the wait is over: 4 is a gap
    assert offer(order, 4, 2.1) == "late"  # it came after 5 was served
    assert offer(order, 4, 2.2) == "duplicate"  # and its copies are dropped too
    # a sequence number seen with other bytes, or one far behind: the vehicle restarted
    assert offer(order, 6, 3.0) == "accepted" and offer(order, 0, 3.0, b"new", capture=99.0) == "restart"
    assert served(order, 3.0) == [6, 0]  # what was held first, then the new sequence
    assert offer(order, 1, 3.1, b"new1", capture=100.0) == "accepted" and served(order, 3.1) == [1]
    assert offer(order, 50, 4.0, capture=101.0) == "accepted" and served(order, 4.1) == [50]
    assert offer(order, 2, 4.2, b"new2", capture=102.0) == "restart"  # 48 behind: beyond the window
    # wait 0: nothing is held, a hole is a gap at once
    eager = Reorder(window=8, wait_s=0.0)
    offer(eager, 0, 0.0)
    offer(eager, 2, 0.0)
    assert served(eager, 0.0) == [0, 2]


def test_a_copy_of_a_frame_rejected_for_its_content_is_a_retry_until_a_later_frame_is_served():
    order = Reorder(window=8, wait_s=0.05)
    assert offer(order, 0, 0.0) == "accepted" and served(order, 0.0) == [0]
    order.reopen(0)  # frame 0's blobs were bad
    assert offer(order, 0, 0.1) == "retry" and served(order, 0.1) == [0]  # the same header: served again
    assert offer(order, 0, 0.2) == "duplicate"  # once: a copy of the retry is a duplicate again
    assert offer(order, 1, 0.3) == "accepted" and served(order, 0.3) == [1]
    order.reopen(1)
    assert offer(order, 2, 0.4) == "accepted" and served(order, 0.4) == [2]
    assert offer(order, 1, 0.5) == "late"  # a later frame was served first: never paired backwards


@pytest.fixture(scope="module")
def frames(sample_root):
    sequence = open_kitti_sequence(sample_root, "06").truncated(8)
    return sequence.camera.scaled(*SIZE), [(resize(f.left, *SIZE), resize(f.right, *SIZE))
                                           for f in (sequence.frame(i) for i in range(8))]


def test_a_swapped_pair_a_duplicate_and_a_late_frame_through_a_worker(frames):
    camera, images = frames
    endpoint = free_endpoint()
    settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=60)
    with start_router(endpoint), VehicleClient("car-order", camera, settings) as client:
        from worker.worker import Worker

        with Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-order", hypotheses=30, linear_only=True,
                                   behind_policy="queue", reorder_wait_ms=500, max_age_ms=0)):
            client.wait_for_worker(10)
            payloads = [client.publisher.encode(left, right, seq=i)[1] for i, (left, right) in enumerate(images)]
            results = {}
            for seq in (0, 1):
                client.publisher.publish(payloads[seq])
                results[seq] = client.result(seq)
            client.publisher.publish(payloads[3])  # swapped on the way
            client.publisher.publish(payloads[2])
            results[2], results[3] = client.result(2), client.result(3)
            client.publisher.publish(payloads[4])
            client.publisher.publish(payloads[4])  # a duplicate (a replay of the same bytes)
            results[4] = client.result(4)
            client.publisher.publish(payloads[6])  # 5 comes later than the worker waits for it
            results[6] = client.result(6)
            client.publisher.publish(payloads[5])
            results[5] = client.result(5)
            client.publisher.publish(payloads[7])
            results[7] = client.result(7)
            time.sleep(0.5)  # a second answer to the duplicate, if any, would be here by now
            assert client.results.drain() == []
            status = list_workers(client.session, timeout=5.0)[0]
    assert [s for s, r in sorted(results.items()) if r.reset] == [0, 6]  # the swap caused none
    assert [(results[s].status, results[s].header.prev_seq) for s in (1, 2, 3, 4)] == [("ok", s - 1) for s in (1, 2, 3, 4)]
    assert results[6].header.reset_reason == "gap: expected seq 5, got 6 (1 frame(s) missing)"
    assert results[5].status == "skipped" and results[5].reason.startswith("late: arrived after seq 6 was served")
    assert results[7].status == "ok" and results[7].header.prev_seq == 6
    assert status["stats"]["duplicates"] == 1 and status["stats"]["late"] == 1 and status["stats"]["reset"] == 2
