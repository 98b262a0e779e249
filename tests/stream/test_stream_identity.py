"""Streaming through a real router + worker gives exactly what ``egomotion run`` gives (the bundled sample; a synthetic
lead vehicle for the restart fallback)."""
from __future__ import annotations

import csv

import numpy as np
import pytest

from clients.stream import VehicleClient, list_workers
from egomotion.cli import main
from egomotion.data.kitti import open_kitti_sequence
from egomotion.odometry import SequenceOdometry
from egomotion.poses import read_kitti_poses
from egomotion.settings.streaming import StreamSettings, WorkerSettings
from egomotion.transport import start_router
from stream_support import FAST_ESTIMATOR, free_endpoint
from worker.worker import Worker, estimator_from_settings

FRAMES = 5
WORKER = dict(size="448x128", hypotheses=30, linear_only=True)  # the same settings as FAST_ESTIMATOR


@pytest.fixture(scope="module")
def served():
    endpoint = free_endpoint()
    with start_router(endpoint) as router:
        worker = Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-identity", send_valid_mask=True,
                                       **WORKER)).start()
        try:
            yield endpoint, worker
        finally:
            worker.stop()
    assert router.closed


def test_stream_command_writes_the_poses_of_egomotion_run(served, sample_root, tmp_path):
    endpoint, worker = served
    run_dir, stream_dir = tmp_path / "run", tmp_path / "stream"
    assert main(["run", "--data", str(sample_root), "--sequence", "06", "--out", str(run_dir),
                 "--max-frames", str(FRAMES), "--quiet", *FAST_ESTIMATOR]) == 0
    assert main(["stream", "--data", str(sample_root), "--sequence", "06", "--out", str(stream_dir),
                 "--connect", endpoint, "--max-frames", str(FRAMES), "--vehicle", "replay-06", "--quiet",
                 "--timeout", "60"]) == 0

    assert (stream_dir / "poses.txt").read_text() == (run_dir / "poses.txt").read_text()
    poses = read_kitti_poses(stream_dir / "poses.txt")
    assert len(poses) == FRAMES and np.linalg.norm(poses[-1][:3, 3]) > 1.0  # it really moved

    rows = list(csv.DictReader(open(stream_dir / "stream.csv")))
    assert [int(r["seq"]) for r in rows] == list(range(FRAMES))
    assert [r["frame"] for r in rows] == [str(i) for i in range(FRAMES)]
    assert rows[0]["status"] == "no_estimate" and rows[0]["reset"] == "1" and "start" in rows[0]["reason"]
    run_status = [r["status"] for r in csv.DictReader(open(run_dir / "motion.csv"))]
    assert [r["status"] for r in rows[1:]] == run_status
    assert all(float(r["latency_ms"]) > 0 for r in rows) and {r["worker_id"] for r in rows} == {"w-identity"}


def test_results_carry_the_offline_mask_depth_and_accumulated_pose(served, sample_root):
    endpoint, _ = served
    sequence = open_kitti_sequence(sample_root, "06").truncated(3)
    offline = estimator_from_settings(WorkerSettings(**WORKER))
    frames = [sequence.frame(i) for i in range(3)]
    expected, odometry = [], SequenceOdometry(offline)
    for a, b in zip(frames, frames[1:]):  # the worker guides each pair by the vehicle's previous motion, so does this
        expected.append(offline.step(a.left, a.right, b.left, sequence.camera, guide=odometry.guide(a.index, b.index)))
        odometry.record(a.index, b.index, expected[-1])

    with VehicleClient("car-identity", sequence.camera, StreamSettings(zenoh_connect=[endpoint])) as client:
        client.wait_for_worker(10)
        results = [client.request(f.left, f.right, timeout=60) for f in frames]
        statuses = list_workers(client.session)
    assert [s["worker_id"] for s in statuses] == ["w-identity"]

    first, *rest = results
    assert first.reset and first.header.origin_seq == 0
    np.testing.assert_array_equal(first.accumulated_pose, np.eye(4))
    accumulated = np.eye(4)
    for i, (result, motion) in enumerate(zip(rest, expected), start=1):
        assert result.status == motion.status and result.header.prev_seq == i - 1 and not result.reset
        np.testing.assert_array_equal(result.pose, motion.pose)
        np.testing.assert_array_equal(result.header.v, motion.v)
        np.testing.assert_array_equal(result.inlier_mask, motion.inlier_mask)
        np.testing.assert_array_equal(result.valid_mask, motion.valid_mask)  # sent: send_valid_mask
        assert result.valid_mask.sum() > result.inlier_mask.sum() > 0
        np.testing.assert_allclose(result.depth, motion.depth, rtol=1e-3)  # float16 on the wire
        assert (result.depth > 0).sum() == (motion.depth > 0).sum()
        assert result.header.inlier_ratio == motion.inlier_ratio
        accumulated = accumulated @ motion.pose
        np.testing.assert_array_equal(result.accumulated_pose, accumulated)
        assert result.header.frontend == offline.frontend.name and result.header.model_id == offline.frontend.model_id
        assert result.header.timings_ms["decode"] > 0 and result.latency_s > 0
    # request() waits for each answer, so the worker had time to prepare the next step ahead (its SGBM
    # disparity; unless the next frame beat it to the queue): the identity above holds for prepared steps
    assert any("estimator_prepared_ahead" in r.header.timings_ms for r in rest)


def test_a_worker_guides_a_restart_without_a_sparse_pose_by_the_vehicles_previous_motion():
    """The synthetic lead vehicle (tests/odometry/test_motion_prior.py): the chain restarts at seq 8, where KLT + PnP find no
    pose. The worker guides that pair by the vehicle's previous motion, as ``egomotion run`` does, so its answer is
    the offline one and the rig's motion, not the truck's."""
    from egomotion.data.synthetic import make_following_scene, render_sequence

    frames = render_sequence(10, 448, 128, seed=1, scene=make_following_scene(1, weave=0.2))
    camera = frames[0].camera
    settings = dict(size="native")  # the renders are at the processing size already; defaults otherwise
    offline, expected = estimator_from_settings(WorkerSettings(**settings)), []
    odometry = SequenceOdometry(offline)
    for index, (a, b) in enumerate(zip(frames, frames[1:])):
        expected.append(offline.solve(offline.measure(a.left, a.right, b.left, camera,
                                                      guide=odometry.guide(index, index + 1))))
        odometry.record(index, index + 1, expected[-1])
    endpoint = free_endpoint()
    with start_router(endpoint):
        worker = Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-restart", **settings)).start()
        try:
            with VehicleClient("car-restart", camera, StreamSettings(zenoh_connect=[endpoint])) as client:
                client.wait_for_worker(10)
                results = [client.request(f.left, f.right, timeout=60) for f in frames]
        finally:
            worker.stop()
    restart = results[9]  # the pair (8, 9)
    assert restart.header.prev_seq == 8 and not restart.reset
    np.testing.assert_array_equal(restart.pose, expected[8].pose)
    assert np.linalg.norm(restart.pose[:3, 3] - frames[8].pose[:3, 3]) < 0.05
    assert np.count_nonzero(restart.inlier_mask & frames[8].moving_mask) < 0.01 * np.count_nonzero(restart.inlier_mask)
