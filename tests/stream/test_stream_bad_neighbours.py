"""A bad message never costs a good one: a header that breaks the JSON parser is that frame's `malformed` answer and
the frame behind it in the same turn is served; a frame first received truncated is estimated when its whole copy
follows; the SDK counts a result that breaks its parser and goes on."""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import pytest

from clients.stream import ResultSubscriber, VehicleClient
from egomotion.data.kitti import open_kitti_sequence
from egomotion.images import resize
from egomotion.protocol import ResultHeader, encode_result, envelope
from egomotion.settings.streaming import StreamSettings, WorkerSettings
from egomotion.transport import open_session, start_router
from stream_support import free_endpoint, wait_until
from worker.worker import Worker

SIZE = (448, 128)
WORKER = "w-neighbours"


def deeply_nested(kind: str, **fields: object) -> bytes:
    """A v1 envelope whose JSON header nests 20,000 arrays (deeper than Python's JSON parser recurses)."""
    text = ",".join(f'"{k}":{v}' for k, v in {"version": 1, "kind": f'"{kind}"', "blobs": "[]", **fields}.items())
    header = ("{" + text + ',"deep":' + "[" * 20_000 + "]" * 20_000 + "}").encode()
    return envelope.PREFIX.pack(envelope.MAGIC, envelope.VERSION, 0, len(header)) + header


@pytest.fixture(scope="module")
def served(sample_root):
    endpoint = free_endpoint()
    sequence = open_kitti_sequence(sample_root, "06").truncated(4)
    images = [(resize(f.left, *SIZE), resize(f.right, *SIZE)) for f in (sequence.frame(i) for i in range(4))]
    with start_router(endpoint), Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id=WORKER, size="448x128",
                                                       hypotheses=30, linear_only=True)) as worker:
        yield endpoint, sequence.camera.scaled(*SIZE), images, worker


@contextmanager
def streaming(served, vehicle: str) -> Iterator[VehicleClient]:
    """A vehicle served by the module's worker, its frame 0 answered (a reset)."""
    endpoint, camera, images, _ = served
    with VehicleClient(vehicle, camera, StreamSettings(zenoh_connect=[endpoint], result_timeout_s=60)) as client:
        client.wait_for_worker(10)
        assert client.request(*images[0]).reset
        yield client


def test_a_header_too_deep_for_the_parser_is_malformed_and_the_frame_behind_it_is_served(served):
    _, _, images, worker = served
    with streaming(served, "car-deep") as client:
        internal_before = worker.stats["internal_errors"]
        # sent back to back (while the worker estimates frame 1, or all three at once): one turn takes the bad
        # frame and frame 2
        client.send(*images[1])
        client.publisher.publish(deeply_nested("frame", vehicle_id='"car-deep"', seq=2))
        good = client.send(*images[2])
        assert client.result(1).status in ("ok", "stale")  # stale: superseded by frame 2 in the same turn
        bad = next(r for r in client.results.iter(timeout=60) if r.seq is None)
        assert bad.status == "error" and bad.header.error_code == "malformed" and "nests" in bad.reason, bad.header
        answer = client.result(good)
        assert answer.status == "ok" and not answer.reset and answer.header.prev_seq in (0, 1), answer.header
        assert worker.stats["internal_errors"] == internal_before


def test_a_frame_received_truncated_then_whole_is_estimated(served):
    images = served[2]
    with streaming(served, "car-retry") as client:
        assert client.request(*images[1]).status == "ok"
        _, whole = client.publisher.encode(*images[2], seq=2)
        client.publisher.publish(whole[:-1000])
        first = client.result(2)
        assert first.status == "error" and first.header.error_code == "truncated", first.header
        client.publisher.publish(whole)
        again = client.result(2)
        assert again.status == "ok" and not again.reset and again.header.prev_seq == 1, again.header
        follow = client.request(*images[3])  # the pairing goes on from the whole copy
        assert follow.status == "ok" and follow.header.prev_seq == 2 and not follow.reset, follow.header


def test_the_sdk_counts_a_result_too_deep_for_its_parser_and_goes_on(served):
    endpoint, _, _, _ = served
    settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=10)
    vehicle = "car-deep-result"
    with ResultSubscriber(vehicle, settings, verify_owner=False) as results, open_session(settings) as sender:
        key = results.subscriptions[0]
        sender.put(key.replace("*", WORKER), deeply_nested("result", vehicle_id=f'"{vehicle}"', seq=0))
        valid = ResultHeader(vehicle_id=vehicle, seq=1, status="skipped", reason="test", worker_id=WORKER)
        sender.put(key.replace("*", WORKER), encode_result(valid))
        assert results.get(timeout=10).seq == 1
        wait_until(lambda: results.invalid_messages == 1, 5, "the deep result to be counted")
