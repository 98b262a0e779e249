"""When frames come faster than the estimator: skip to the newest (default) or queue; every frame is answered (a dropped
one ``stale`` or ``overloaded``)."""
from __future__ import annotations

import pytest

from clients.stream import VehicleClient
from egomotion.data.kitti import open_kitti_sequence
from egomotion.images import resize
from egomotion.settings.streaming import StreamSettings, WorkerSettings
from egomotion.transport import start_router
from stream_support import free_endpoint
from worker.worker import Worker

SIZE = (448, 128)
BURST = 6


@pytest.fixture(scope="module")
def frames(sample_root):
    sequence = open_kitti_sequence(sample_root, "06").truncated(BURST)
    return sequence.camera.scaled(*SIZE), [
        (resize(f.left, *SIZE), resize(f.right, *SIZE)) for f in (sequence.frame(i) for i in range(BURST))]


def burst(policy: str, max_queue: int, frames) -> dict[int, object]:
    """Publish BURST pre-encoded frames back to back (well under one estimator step) and collect the answers."""
    camera, images = frames
    endpoint = free_endpoint()
    with start_router(endpoint), Worker(WorkerSettings(
            zenoh_connect=[endpoint], worker_id=f"w-{policy}", hypotheses=30, linear_only=True,
            behind_policy=policy, max_queue=max_queue, max_age_ms=0)):
        with VehicleClient(f"car-{policy}", camera, StreamSettings(zenoh_connect=[endpoint])) as client:
            client.wait_for_worker(10)
            payloads = [client.publisher.encode(left, right)[1] for left, right in images]
            for payload in payloads:
                client.publisher.publish(payload)
            results = {seq: client.result(seq, timeout=120) for seq in range(BURST)}
            assert client.results.drain() == []  # nothing answered twice
    return results


def check_chain(results: dict) -> list[int]:
    """The processed frames form one pairing chain: each pairs with the previous processed frame."""
    processed = [s for s, r in sorted(results.items()) if r.status in ("ok", "no_estimate")]
    assert results[processed[0]].reset
    for before, after in zip(processed, processed[1:]):
        assert results[after].header.prev_seq == before and results[after].status == "ok"
    return processed


def test_newest_policy_skips_and_reports_every_skipped_frame(frames):
    results = burst("newest", 16, frames)
    processed = check_chain(results)
    stale = [s for s, r in results.items() if r.status == "stale"]
    assert stale and sorted(processed + stale) == list(range(BURST))
    assert processed[-1] == BURST - 1  # the newest frame is always served
    for seq in stale:
        assert results[seq].reason.startswith("worker behind: superseded by newer frame seq")
        assert results[seq].header.late_ms >= 0


def test_queue_policy_serves_every_frame_in_order_up_to_max_queue(frames):
    results = burst("queue", 16, frames)
    assert check_chain(results) == list(range(BURST))
    bounded = burst("queue", 2, frames)
    skipped = [s for s, r in bounded.items() if r.status == "overloaded"]
    assert skipped, "a queue of 2 must overflow with this burst"
    assert all("more than 2 frames pending" in bounded[s].reason for s in skipped)
    assert sorted(check_chain(bounded) + skipped) == list(range(BURST))
