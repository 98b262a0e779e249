"""Foxglove's live WebSocket server: a client speaking Foxglove's protocol connects, subscribes and receives the
live pose channel, from the server itself, from a worker with the ``foxglove`` setting, and from
``egomotion stream --foxglove`` (the vehicle side)."""
from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from egomotion.data.kitti import open_kitti_sequence
from egomotion.foxglove.address import FoxgloveAddressError, parse_address
from egomotion.foxglove.channels import PairView
from egomotion.foxglove.live import LiveServer
from egomotion.images import resize
from egomotion.settings import SettingsError, load_settings
from egomotion.settings.streaming import StreamSettings, WorkerSettings
from egomotion.transport import start_router
from foxglove_support import receive_topics
from service_harness import free_port
from stream_support import REPO, free_endpoint

SIZE = (448, 128)


def position(message) -> list[float]:
    p = message.pose.position
    return [p.x, p.y, p.z]


def test_a_foxglove_client_subscribes_and_receives_the_live_pose():
    with LiveServer("127.0.0.1:0") as server:
        assert server.port > 0
        stop = threading.Event()

        def feed() -> None:  # a pair every 50 ms until the client has what it waits for
            k = 0
            while not stop.is_set():
                pose = np.eye(4)
                pose[2, 3] = float(k)
                server.log("car-1", PairView(pose=pose, stamp_s=100.0 + k, left=np.zeros((24, 32), np.uint8),
                                             inlier_mask=np.ones((12, 16), bool)))
                k += 1
                time.sleep(0.05)

        feeder = threading.Thread(target=feed)
        feeder.start()
        try:
            got = asyncio.run(receive_topics(f"ws://127.0.0.1:{server.port}",
                                             ["/car-1/egomotion/pose", "/car-1/camera/left"], 3, timeout=20))
        finally:
            stop.set()
            feeder.join()
    poses = got["/car-1/egomotion/pose"]
    assert all(msg.frame_id == "car-1/odom" for _, msg in poses)
    forward = [position(msg)[2] for _, msg in poses]
    assert forward == sorted(forward) and len(set(forward)) == 3  # consecutive live pairs, in order
    for log_time, msg in poses:  # stamped with the pair's time, on the wire and in the message
        assert log_time == round((100.0 + position(msg)[2]) * 1e9)
        assert msg.timestamp.seconds == 100 + int(position(msg)[2])
    assert all(msg.format == "jpeg" for _, msg in got["/car-1/camera/left"])


def test_addresses_are_checked_with_a_clear_error():
    assert parse_address("0.0.0.0:8765") == ("0.0.0.0", 8765)
    assert parse_address("[::1]:0") == ("::1", 0)
    for bad in ("8765", "host:", "host:http", "host:70000"):
        with pytest.raises(FoxgloveAddressError, match="HOST:PORT"):
            parse_address(bad)
    with pytest.raises(SettingsError, match="foxglove.*EGOMOTION_FOXGLOVE"):
        load_settings(WorkerSettings, None, foxglove="localhost")
    with LiveServer("127.0.0.1:0") as taken:
        with pytest.raises(OSError, match=f"cannot listen on 127.0.0.1:{taken.port}"):
            LiveServer(f"127.0.0.1:{taken.port}")


@pytest.fixture(scope="module")
def frames(sample_root):
    sequence = open_kitti_sequence(sample_root, "06").truncated(6)
    return sequence.camera.scaled(*SIZE), [(resize(f.left, *SIZE), resize(f.right, *SIZE))
                                           for f in (sequence.frame(i) for i in range(6))]


def test_a_worker_with_the_foxglove_setting_shows_each_vehicle_live(frames):
    from clients.stream import VehicleClient
    from worker.worker import Worker

    camera, images = frames
    endpoint = free_endpoint()
    settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=60)
    with start_router(endpoint), VehicleClient("car-fox", camera, settings) as client, \
            Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-fox", hypotheses=30, linear_only=True,
                                  foxglove="127.0.0.1:0")) as worker:
        client.wait_for_worker(10)
        results = {}
        stop = threading.Event()

        def drive() -> None:  # the vehicle loops over its frames until the viewer has seen two pairs
            seq = 0
            while not stop.is_set():
                left, right = images[seq % len(images)]
                result = client.request(left, right, timeout=60)
                results[result.seq] = result
                seq += 1

        vehicle = threading.Thread(target=drive)
        vehicle.start()
        try:
            got = asyncio.run(receive_topics(f"ws://127.0.0.1:{worker.foxglove.port}",
                                             ["/car-fox/egomotion/pose", "/car-fox/egomotion/depth"], 2,
                                             timeout=60))
        finally:
            stop.set()
            vehicle.join()
    by_time = {round(r.header.capture_time * 1e9): r for r in results.values()}
    for log_time, msg in got["/car-fox/egomotion/pose"]:
        np.testing.assert_allclose(position(msg), by_time[log_time].accumulated_pose[:3, 3], atol=1e-9)
    _, depth = got["/car-fox/egomotion/depth"][0]
    assert (depth.width, depth.height, depth.encoding) == (*SIZE, "32FC1")


def test_a_worker_whose_foxglove_port_is_taken_does_not_start_and_leaves_zenoh():
    from clients.stream import list_workers
    from egomotion.transport import open_session
    from worker.worker import Worker

    endpoint = free_endpoint()
    with start_router(endpoint), LiveServer("127.0.0.1:0") as taken:
        worker = Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-taken", hypotheses=30,
                                       linear_only=True, foxglove=f"127.0.0.1:{taken.port}"))
        with pytest.raises(OSError, match=f"cannot listen on 127.0.0.1:{taken.port}"):
            worker.start()
        session = open_session(StreamSettings(zenoh_connect=[endpoint]))
        try:
            assert list_workers(session, timeout=1.0) == []  # no status, no token: nobody thinks it serves
        finally:
            session.close()


def test_egomotion_stream_foxglove_serves_the_vehicle_live(sample_root, tmp_path):
    from worker.worker import Worker

    endpoint = free_endpoint()
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    with start_router(endpoint), Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-stream",
                                                       hypotheses=30, linear_only=True)):
        out = tmp_path / "stream"
        proc = subprocess.Popen(
            [sys.executable, "-m", "egomotion", "stream", "--connect", endpoint, "--data", str(sample_root),
             "--sequence", "06", "--out", str(out), "--max-frames", "30", "--send-size", "448x128", "--rate", "5",
             "--quiet", "--foxglove", f"127.0.0.1:{port}"],
            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            lines: list[str] = []  # the SDK logs its own line too
            while not any(f"Foxglove live server on ws://127.0.0.1:{port}" in line for line in lines):
                lines.append(proc.stderr.readline())
                assert lines[-1] and len(lines) < 20, lines
            got = asyncio.run(receive_topics(f"ws://127.0.0.1:{port}",
                                             ["/egomotion/pose", "/egomotion/ground_truth", "/egomotion/inliers"], 2,
                                             timeout=60))
        finally:
            proc.terminate()
            proc.wait(timeout=30)
            proc.stderr.close()
    poses = got["/egomotion/pose"]
    assert all(msg.frame_id == "odom" for _, msg in poses)
    assert position(poses[-1][1])[2] > 0.5  # KITTI 06 drives forward, ~1 m a frame
    _, truth = got["/egomotion/ground_truth"][-1]
    assert len(truth.poses) >= 2 and truth.poses[0].position.z == 0.0  # rebased to the first frame
