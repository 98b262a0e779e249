"""The windowed refinement: tracks chained over a window of pairs and refined together
(``egomotion.geometry.window``), a sequence's motions through it (``egomotion.odometry.window``), split runs, and the
streaming worker's refined poses."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.data.kitti import open_kitti_sequence
from egomotion.data.synthetic import render_sequence
from egomotion.estimator_options import EstimatorOptions
from egomotion.geometry.so3 import so3_exp, so3_log
from egomotion.geometry.window import WindowConfig, chain_tracks, refine_window
from egomotion.motion import Motion
from egomotion.odometry import estimate_sequence
from egomotion.protocol import RefinedPose, ResultHeader
from egomotion.odometry.window import FinalMotions, PoseWindow

PAIRS = 3


@pytest.fixture(scope="module")
def street():
    """Four frames of the synthetic street (exact flow, disparity and poses), three pairs."""
    return render_sequence(PAIRS + 1, 448, 128, seed=0)


def _inputs(frames, disparity_noise: float = 0.0):
    rng = np.random.default_rng(1)
    pairs = frames[:-1]
    flows = [f.flow for f in pairs]
    disparities = [f.disparity + rng.normal(0, disparity_noise, f.disparity.shape).astype(np.float32) * (f.disparity > 0)
                   if disparity_noise else f.disparity for f in pairs]
    inliers = [f.flow_valid & f.disparity_valid & ~f.moving_mask for f in pairs]
    return flows, disparities, inliers, [None] * len(pairs)


def _perturbed(poses: np.ndarray) -> np.ndarray:
    """The poses with a 3 % scale error and a 2 mrad rotation error each, like a poor two-frame estimate."""
    out = poses.copy()
    out[:, :3, 3] *= 1.03
    out[:, :3, :3] = so3_exp(np.array([0.002, -0.001, 0.001])) @ out[:, :3, :3]
    return out


def _errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Largest translation (m) and rotation (rad) error over the pairs."""
    t = max(float(np.linalg.norm(a[:3, 3] - b[:3, 3])) for a, b in zip(estimate, truth))
    r = max(float(np.linalg.norm(so3_log(a[:3, :3].T @ b[:3, :3]))) for a, b in zip(estimate, truth))
    return t, r


def test_tracks_follow_the_exact_flow_and_see_every_frame(street):
    flows, disparities, inliers, valids = _inputs(street)
    tracks = chain_tracks(flows, disparities, inliers, valids, WindowConfig(tracks=300))
    assert 200 <= tracks.count <= 300 and tracks.frames == PAIRS + 1
    assert set(np.unique(tracks.frame)) == set(range(PAIRS + 1))
    # every frame but the newest has a disparity where the track goes on; the newest has positions only
    assert np.isnan(tracks.disparity[tracks.frame == PAIRS]).all()
    assert np.isfinite(tracks.disparity[tracks.frame == 0]).all()


def test_the_window_recovers_the_exact_poses_from_a_poor_guess(street):
    truth = np.stack([f.pose for f in street[:-1]])
    guess = _perturbed(truth)
    flows, disparities, inliers, valids = _inputs(street)
    config = WindowConfig(max_iterations=50)
    result = refine_window(chain_tracks(flows, disparities, inliers, valids, config), guess, street[0].camera, config)
    assert result.ok and result.tracks > 100
    before, after = _errors(guess, truth), _errors(result.relative, truth)
    assert after[0] < before[0] / 20 and after[1] < before[1] / 20


def test_with_noisy_disparity_the_window_still_beats_the_guess(street):
    truth = np.stack([f.pose for f in street[:-1]])
    guess = _perturbed(truth)
    flows, disparities, inliers, valids = _inputs(street, disparity_noise=0.3)
    result = refine_window(chain_tracks(flows, disparities, inliers, valids), guess, street[0].camera)
    assert result.ok
    before, after = _errors(guess, truth), _errors(result.relative, truth)
    assert after[0] < before[0] / 3 and after[1] < before[1] / 3


def test_final_motions_hand_each_motion_on_once_in_order_and_a_skipped_pair_breaks_the_chain(street):
    camera = street[0].camera
    flows, disparities, inliers, _ = _inputs(street)

    def motion(k: int) -> Motion:
        return Motion("ok", street[k].pose.copy(), np.zeros(3), np.zeros(3), inliers[k], None, 1.0)

    out: list[Motion] = []
    final = FinalMotions(PoseWindow(2), out.append)
    final.add(motion(0), flows[0], disparities[0], camera)
    assert out == []  # pair 0 is still in the window
    final.add(motion(1), flows[1], disparities[1], camera)
    assert len(out) == 1 and "window" in out[0].timings_ms  # pair 0 left the window: final
    final.add(Motion.no_estimate("skipped", (128, 448)))  # a skipped pair: everything held is final, then it
    assert [m.status for m in out] == ["ok", "ok", "no_estimate"] and len(final.window) == 0
    final.add(motion(2), flows[2], disparities[2], camera)
    final.flush()
    assert [m.status for m in out] == ["ok", "ok", "no_estimate", "ok"]
    np.testing.assert_array_equal(out[3].pose, street[2].pose)  # a window of one pair refines nothing


@pytest.fixture(scope="module")
def clip(sample_root):
    return open_kitti_sequence(sample_root, "06").truncated(10)


def test_a_windowed_run_keeps_one_motion_per_pair_in_order_and_split_runs_give_one_process(clip):
    windowed = EstimatorOptions(window=PAIRS).build()
    seen: list[int] = []
    one = estimate_sequence(clip, windowed, progress=lambda done, total, m: seen.append(done), processes=1)
    assert len(one) == len(clip) - 1 and seen == list(range(1, len(clip)))
    assert all(m.ok for m in one)
    # chunks 0-8 and 8-9: the first also estimates the PAIRS - 1 pairs after it, so its last windows are whole;
    # the second's one pair is the end of the chain, whose window is that pair alone in one process too
    split = estimate_sequence(clip, windowed, processes=2)
    for a, b in zip(one, split):
        np.testing.assert_array_equal(a.pose, b.pose)
    plain = estimate_sequence(clip, EstimatorOptions().build(), processes=1)
    moved = [float(np.linalg.norm(a.pose[:3, 3] - b.pose[:3, 3])) for a, b in zip(one, plain)]
    assert 0 < max(moved) < 0.1  # refined, close to the two-frame motions


def test_a_result_without_refined_poses_has_no_such_key_and_one_with_them_round_trips():
    base = dict(vehicle_id="car", seq=3, status="ok", worker_id="w")
    assert "refined_poses" not in ResultHeader(**base).model_dump(mode="json")
    refined = [RefinedPose(prev_seq=1, seq=2, pose=np.eye(4).tolist())]
    header = ResultHeader(**base, refined_poses=refined)
    assert ResultHeader.model_validate(header.model_dump(mode="json")) == header


def test_a_windowed_worker_answers_every_frame_at_once_and_sends_the_refined_poses_with_the_next(sample_root):
    from clients.stream import Trajectory, VehicleClient
    from egomotion.images import resize
    from egomotion.settings.streaming import StreamSettings, WorkerSettings
    from egomotion.transport import start_router
    from stream_support import free_endpoint
    from worker.worker import Worker

    size = (448, 128)
    sequence = open_kitti_sequence(sample_root, "06").truncated(5)
    camera = sequence.camera.scaled(*size)
    images = [(resize(f.left, *size), resize(f.right, *size)) for f in (sequence.frame(i) for i in range(5))]
    endpoint = free_endpoint()
    settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=60)
    with start_router(endpoint), VehicleClient("car-window", camera, settings) as client:
        with Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-window", window=PAIRS,
                                   behind_policy="queue")):
            client.wait_for_worker(10)
            results = []
            for seq, (left, right) in enumerate(images):
                client.publisher.publish(client.publisher.encode(left, right, seq=seq)[1])
                results.append(client.result(seq))
    assert [r.status for r in results] == ["no_estimate", "ok", "ok", "ok", "ok"]
    # each answer carries what the window refined after the one before: nothing until it held two pairs
    assert [[(a, b) for a, b, _ in r.refined_poses] for r in results] == [
        [], [], [], [(0, 1), (1, 2)], [(0, 1), (1, 2), (2, 3)]]
    trajectory = Trajectory()
    for result in results:
        trajectory.add(result)
    poses = trajectory.poses(5)
    # the refined pose of (2, 3) replaced its answer's; the newest pair keeps its answer until refined
    np.testing.assert_array_equal(poses[3], poses[2] @ results[4].refined_poses[2][2])
    assert not np.array_equal(results[4].refined_poses[2][2], results[3].pose)
    np.testing.assert_array_equal(poses[4], poses[3] @ results[4].pose)
    backwards = Trajectory()
    for result in reversed(results):  # the latest refinement wins in whatever order the results are added
        backwards.add(result)
    np.testing.assert_array_equal(backwards.poses(5), poses)


def test_the_analytic_jacobian_matches_finite_differences(street):
    from egomotion.geometry.window import _Window

    flows, disparities, inliers, valids = _inputs(street, disparity_noise=0.3)
    config = WindowConfig(tracks=100)
    problem = _Window(chain_tracks(flows, disparities, inliers, valids, config),
                      _perturbed(np.stack([f.pose for f in street[:-1]])), street[0].camera, config)
    x = np.concatenate((np.random.default_rng(0).normal(0, 0.01, 6 * PAIRS), problem.d0 + 0.1))
    analytic = problem.jacobian(x).toarray()
    steps = 1e-6 * np.maximum(1.0, np.abs(x))
    numeric = np.stack([(problem.residuals(x + h * e) - problem.residuals(x - h * e)) / (2 * h)
                        for h, e in zip(steps, np.eye(x.size))], axis=1)  # central differences
    assert np.abs(analytic - numeric).max() < 1e-6 * np.abs(numeric).max()


def test_the_cli_and_a_service_job_build_the_window_and_the_run_writes_the_refined_trajectory(sample_root, tmp_path):
    from egomotion.cli import main
    from egomotion.odometry import window_pairs
    from egomotion.poses import accumulate, read_kitti_poses
    from egomotion.settings.service import ServiceSettings
    from egomotion.protocol.jobs import JobOptions
    from service.runner import build_estimator

    assert window_pairs(build_estimator(JobOptions(window=PAIRS), ServiceSettings())) == PAIRS
    assert window_pairs(build_estimator(JobOptions(), ServiceSettings())) == 0  # off by default
    out = tmp_path / "run"
    code = main(["run", "--data", str(sample_root), "--sequence", "06", "--out", str(out), "--max-frames", "6",
                 "--window", str(PAIRS), "--processes", "1", "--quiet"])
    assert code == 0
    sequence = open_kitti_sequence(sample_root, "06").truncated(6)
    motions = estimate_sequence(sequence, EstimatorOptions(window=PAIRS).build())
    np.testing.assert_allclose(read_kitti_poses(out / "poses.txt"), accumulate([m.pose for m in motions]), atol=1e-6)


def test_at_native_size_the_window_works_on_the_front_ends_working_size_maps(sample_root):
    """The classical front end makes its native maps at a working size (620x188) and the estimator enlarges the
    motion's masks to native: the window takes them back to the maps' size exactly and refines there."""
    import cv2

    from egomotion.camera import Camera
    from egomotion.odometry.window import _at_size

    small = np.random.default_rng(0).random((188, 620)) > 0.5
    large = cv2.resize(small.view(np.uint8), (1241, 376), interpolation=cv2.INTER_NEAREST).view(bool)
    np.testing.assert_array_equal(_at_size(large, Camera(700.0, 700.0, 310.0, 94.0, 0.5, 620, 188)), small)

    sequence = open_kitti_sequence(sample_root, "06").truncated(4)
    windowed = estimate_sequence(sequence, EstimatorOptions(size="native", window=PAIRS).build())
    plain = estimate_sequence(sequence, EstimatorOptions(size="native").build())
    assert all(m.ok for m in windowed) and windowed[0].inlier_mask.shape == sequence.camera.size[::-1]
    moved = [float(np.linalg.norm(a.pose[:3, 3] - b.pose[:3, 3])) for a, b in zip(windowed, plain)]
    assert 0 < max(moved) < 0.1
