"""Bad frames get an error result naming the problem on .../errors, and serving goes on around them."""
from __future__ import annotations

import numpy as np
import pytest

from clients.stream import FrameRejected, ResultSubscriber, VehicleClient
from egomotion.data.kitti import open_kitti_sequence
from egomotion.images import resize
from egomotion.protocol import keys
from egomotion.settings.streaming import StreamSettings, WorkerSettings
from egomotion.transport import open_session, start_router
from stream_support import forge_frame, free_endpoint
from worker.worker import Worker

SIZE = (448, 128)
LIMIT = 512 * 1024  # the worker's max_frame_bytes in this test


@pytest.fixture(scope="module")
def setup(sample_root):
    endpoint = free_endpoint()
    sequence = open_kitti_sequence(sample_root, "06").truncated(8)
    with start_router(endpoint):
        worker = Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-errors", size="448x128",
                                       hypotheses=30, linear_only=True, max_frame_bytes=LIMIT)).start()
        try:
            yield endpoint, sequence
        finally:
            worker.stop()


def small(frame):
    return resize(frame.left, *SIZE), resize(frame.right, *SIZE)


def test_each_bad_frame_gets_a_named_error_and_the_streams_go_on(setup):
    endpoint, sequence = setup
    settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=60)
    session = open_session(settings)
    errors_seen = []
    watcher = ResultSubscriber("car-bad", settings, session, callback=lambda r: errors_seen.append(r.key))
    bad = VehicleClient("car-bad", sequence.camera, settings, session=session, send_size=SIZE)
    good = VehicleClient("car-good", sequence.camera, settings, session=session, send_size=SIZE)
    try:
        bad.wait_for_worker(10)
        good.wait_for_worker(10)
        camera = bad.publisher.sent_camera
        frames = [sequence.frame(i) for i in range(8)]
        assert bad.request(frames[0].left, frames[0].right).reset
        assert bad.request(frames[1].left, frames[1].right).status == "ok"
        good_statuses = [good.request(frames[0].left, frames[0].right).status]

        left, right = small(frames[2])
        _, payload = bad.publisher.encode(left, right, seq=2)
        corrupt = bytearray(payload)
        corrupt[-10] ^= 0x55
        truncated = bad.publisher.encode(left, right, seq=3)[1][:-1000]
        _, raw = bad.publisher.encode(left, right, seq=4)
        oversized = forge_frame("car-bad", 4, np.tile(left, (3, 2)), np.tile(right, (3, 2)),
                                camera.scaled(SIZE[0] * 2, SIZE[1] * 3), encoding="raw")
        assert len(oversized) > LIMIT > len(raw)
        wrong_shape = forge_frame("car-bad", 5, left, right[:100], camera)
        unknown_ref = forge_frame("car-bad", 6, left, right, None, camera_ref="never-sent")
        cases = [(2, bytes(corrupt), "corrupt", "CRC32"), (3, truncated, "truncated", "missing"),
                 (4, oversized, "oversized", f"limit is {LIMIT}"), (5, wrong_shape, "wrong_shape", "right"),
                 (6, unknown_ref, "unknown_calibration", "never-sent")]
        for seq, message, code, needle in cases:
            bad.publisher.publish(message)
            result = bad.results.wait_for(seq, timeout=30)
            assert result.status == "error" and result.header.error_code == code, result.header
            assert needle in result.reason, result.reason
            assert result.key == keys.errors_key("w-errors", "car-bad")
            with pytest.raises(FrameRejected, match=code):
                result.raise_for_error()
            # the other vehicle is served in between
            f = frames[1 + len(good_statuses)]
            good_statuses.append(good.request(f.left, f.right).status)

        # a message that is not protocol v1 at all: an error without a sequence number
        bad.publisher.publish(b"\x89PNG this is not a frame")
        garbage = next(r for r in bad.results.iter(timeout=30) if r.seq is None)
        assert garbage.header.error_code == "malformed" and "EGMO" in garbage.reason

        # the damaged frames kept the sequence continuous: frame 7 pairs with frame 1, no reset
        _, payload = bad.publisher.encode(*small(frames[7]), seq=7)
        bad.publisher.publish(payload)
        after = bad.results.wait_for(7, timeout=60)
        assert after.status == "ok" and after.header.prev_seq == 1 and not after.reset
        assert good_statuses == ["no_estimate"] + ["ok"] * len(cases)
        assert sum(k == keys.errors_key("w-errors", "car-bad") for k in errors_seen) == len(cases) + 1
    finally:
        bad.close()
        good.close()
        watcher.close()
        session.close()


def test_a_sequence_gap_and_a_calibration_change_reset_the_pairing(setup):
    endpoint, sequence = setup
    settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=60)
    with VehicleClient("car-gap", sequence.camera, settings, send_size=SIZE) as client:
        client.wait_for_worker(10)
        frames = [sequence.frame(i) for i in range(4)]
        client.request(frames[0].left, frames[0].right)
        assert client.request(frames[1].left, frames[1].right).status == "ok"
        _, payload = client.publisher.encode(frames[2].left, frames[2].right, seq=5)  # frames 2-4 never sent
        client.publisher.publish(payload)
        gap = client.results.wait_for(5)
        assert gap.reset and gap.header.reset_reason == "gap: expected seq 2, got 5 (3 frame(s) missing)"
        assert gap.status == "no_estimate" and gap.header.origin_seq == 5
        assert client.request(frames[3].left, frames[3].right).header.prev_seq == 5

        changed = client.publisher.sent_camera
        changed = type(changed)(**{**changed.to_dict(), "fx": changed.fx * 1.01})
        left, right = small(sequence.frame(4))
        client.publisher.publish(forge_frame("car-gap", 7, left, right, changed))
        reset = client.results.wait_for(7)
        assert reset.reset and reset.header.reset_reason == "calibration changed"
