"""Driving conditions made from a sequence (egomotion.data.conditions): frame steps, mirrored stereo, reversed
playback. The transforms are checked exactly on projected points, against the rotation the 07 clip's own flow
measures, and with the estimator on the bundled sample and on a synthetic turn whose ground truth is exact."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from egomotion.camera import Camera
from egomotion.data.conditions import (Condition, ConditionError, apply_condition, condition_camera,
                                       condition_poses, condition_times, frame_positions, mirror_camera,
                                       mirror_images, mirror_poses, reverse_poses, wide_conditions)
from egomotion.data.kitti import open_kitti_sequence
from egomotion.data.kitti_writer import KittiWriteError, write_kitti_sequence
from egomotion.geometry import so3_exp
from egomotion.poses import relative_poses

CAMERA = Camera(fx=718.856, fy=718.856, cx=607.1928, cy=185.2157, baseline=0.5372, width=1241, height=376)


def _angle_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))))


def _yaw_deg(pose: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(pose[0, 2], pose[2, 2])))


def _trajectory(n: int, seed: int = 0) -> np.ndarray:
    """A drive with a right turn, some pitch and roll, and a world frame that is not the first camera's."""
    rng = np.random.default_rng(seed)
    start = np.eye(4)
    start[:3, :3] = so3_exp(rng.normal(0, 0.3, 3))
    start[:3, 3] = rng.normal(0, 5, 3)
    poses = [start]
    for _ in range(n - 1):
        step = np.eye(4)
        step[:3, :3] = so3_exp(np.array([0.01, 0.06, 0.005]) + rng.normal(0, 0.01, 3))
        step[:3, 3] = [0.1, 0.02, 1.2] + rng.normal(0, 0.05, 3)
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def _project(camera: Camera, cam_from_world: np.ndarray, points: np.ndarray) -> np.ndarray:
    local = (cam_from_world[:3, :3] @ points.T).T + cam_from_world[:3, 3]
    return np.stack([camera.fx * local[:, 0] / local[:, 2] + camera.cx,
                     camera.fy * local[:, 1] / local[:, 2] + camera.cy], axis=1)


def test_the_mirrored_pair_sees_the_mirrored_world_through_its_calibration_and_ground_truth():
    # A point seen at (u, v) by the old right camera at t is seen at (W - 1 - u, v) by the new left camera,
    # whose calibration is mirror_camera's and whose pose is mirror_poses'; the new right camera (the new left one
    # moved by the baseline) sees it where the old left camera saw it, mirrored.
    poses = _trajectory(8)
    offset = np.eye(4)
    offset[0, 3] = CAMERA.baseline
    rng = np.random.default_rng(3)
    camera_0 = poses[0]
    points = (camera_0[:3, :3] @ np.stack([rng.uniform(-15, 15, 200), rng.uniform(-2, 2, 200),
                                           rng.uniform(15, 60, 200)], axis=1).T).T + camera_0[:3, 3]
    mirrored, new_camera = mirror_poses(poses, CAMERA.baseline), mirror_camera(CAMERA)
    assert new_camera.cx == pytest.approx(CAMERA.width - 1 - CAMERA.cx)
    assert (new_camera.fx, new_camera.fy, new_camera.cy, new_camera.baseline) == (
        CAMERA.fx, CAMERA.fy, CAMERA.cy, CAMERA.baseline)
    # the mirrored world's coordinates: the old right camera 0's frame, x -> -x
    world_to_mirrored = np.diag([-1.0, 1, 1, 1]) @ np.linalg.inv(poses[0] @ offset)
    points_m = (world_to_mirrored[:3, :3] @ points.T).T + world_to_mirrored[:3, 3]
    np.testing.assert_allclose(mirrored[0], np.eye(4), atol=1e-12)
    for t in range(len(poses)):
        old_right = _project(CAMERA, np.linalg.inv(poses[t] @ offset), points)
        old_left = _project(CAMERA, np.linalg.inv(poses[t]), points)
        new_left = _project(new_camera, np.linalg.inv(mirrored[t]), points_m)
        new_right = _project(new_camera, np.linalg.inv(mirrored[t] @ offset), points_m)
        np.testing.assert_allclose(new_left[:, 0], CAMERA.width - 1 - old_right[:, 0], atol=1e-6)
        np.testing.assert_allclose(new_left[:, 1], old_right[:, 1], atol=1e-6)
        np.testing.assert_allclose(new_right[:, 0], CAMERA.width - 1 - old_left[:, 0], atol=1e-6)
        np.testing.assert_allclose(new_right[:, 1], old_left[:, 1], atol=1e-6)
        assert np.all(new_left[:, 0] - new_right[:, 0] > 0)  # positive disparity: a rectified pair, left-right


def test_mirroring_turns_a_right_turn_into_a_left_one_and_is_an_involution():
    poses = _trajectory(10)
    rebased = np.linalg.inv(poses[0]) @ poses
    mirrored = mirror_poses(poses, CAMERA.baseline)
    for original, flipped in zip(relative_poses(rebased), relative_poses(mirrored)):
        assert _yaw_deg(original) > 2.0 and _yaw_deg(flipped) == pytest.approx(-_yaw_deg(original), abs=1e-9)
        assert _angle_deg(original[:3, :3]) == pytest.approx(_angle_deg(flipped[:3, :3]), abs=1e-6)
    np.testing.assert_allclose(mirror_poses(mirrored, CAMERA.baseline), rebased, atol=1e-9)
    # leaving out the baseline offset would move the translations by (R - I) b
    no_offset = mirror_poses(poses, 0.0)
    assert np.abs(no_offset[-1][:3, 3] - mirrored[-1][:3, 3]).max() > 0.05


def test_a_reversed_sequence_drives_every_motion_backwards():
    poses = _trajectory(7)
    backwards = reverse_poses(poses)
    np.testing.assert_allclose(backwards[0], np.eye(4), atol=1e-12)
    forward_steps = relative_poses(poses)
    for j, step in enumerate(relative_poses(backwards)):
        np.testing.assert_allclose(step, np.linalg.inv(forward_steps[len(forward_steps) - 1 - j]), atol=1e-9)
        assert step[2, 3] < 0  # a car reversing
    np.testing.assert_allclose(reverse_poses(backwards), np.linalg.inv(poses[0]) @ poses, atol=1e-9)
    times = np.array([0.0, 0.1, 0.25, 0.3, 0.5, 0.6, 0.7])
    reversed_times = condition_times(times, Condition(reversed=True))
    np.testing.assert_allclose(np.diff(reversed_times), np.diff(times)[::-1])
    assert reversed_times[0] == times[0]


def test_frame_steps_mirroring_and_reversal_compose_in_any_order():
    poses = _trajectory(11)
    b = CAMERA.baseline
    stepped = np.linalg.inv(poses[0]) @ poses[::3]
    np.testing.assert_allclose(condition_poses(poses, Condition(3), b), stepped, atol=1e-12)
    both = condition_poses(poses, Condition(3, mirrored=True, reversed=True), b)
    np.testing.assert_allclose(both, reverse_poses(mirror_poses(stepped, b)), atol=1e-9)
    np.testing.assert_allclose(both, mirror_poses(reverse_poses(stepped), b), atol=1e-9)
    assert frame_positions(11, Condition(3, reversed=True)) == [9, 6, 3, 0]
    assert frame_positions(11, Condition(2)) == [0, 2, 4, 6, 8, 10]
    assert condition_camera(CAMERA, Condition(2)) is CAMERA
    assert [c.label for c in wide_conditions((1, 2))] == [
        "k1", "k1 reversed", "k1 mirrored", "k1 mirrored reversed", "k2", "k2 reversed", "k2 mirrored",
        "k2 mirrored reversed"]


def test_bad_conditions_are_refused_with_what_was_wrong():
    with pytest.raises(ConditionError, match="frame_step must be an integer >= 1"):
        Condition(0)
    with pytest.raises(ConditionError, match="fewer than 2 frames"):
        frame_positions(3, Condition(3))
    with pytest.raises(ConditionError, match=r"\(N, 4, 4\)"):
        mirror_poses(np.eye(4), 0.5)


def _flow_rotation(first: np.ndarray, second: np.ndarray, camera: Camera) -> np.ndarray:
    """The rotation of camera 2 in camera 1's frame from KLT flow and the essential matrix."""
    corners = cv2.goodFeaturesToTrack(first, 1500, 0.01, 8)
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(first, second, corners, None, winSize=(21, 21), maxLevel=4)
    good = status.ravel() == 1
    a, b = corners.reshape(-1, 2)[good], tracked.reshape(-1, 2)[good]
    essential, _ = cv2.findEssentialMat(a, b, camera.K, cv2.RANSAC, 0.999, 0.5)
    _, rotation, _, _ = cv2.recoverPose(essential, a, b, camera.K)
    return rotation.T  # recoverPose maps camera-1 points into camera 2


def test_the_07_clips_own_flow_measures_the_transformed_ground_truths_rotation(shared_data):
    # Frames 24-30 of KITTI 07 are inside a turn of ~3 degrees a frame: the flow of the mirrored images measures
    # the mirrored ground truth's rotation (the original's yaw the other way), that of the frames played
    # backwards the reversed ground truth's.
    from egomotion.poses import read_kitti_poses

    root = shared_data / "kitti_odom_07_mono_f000-159"
    poses = read_kitti_poses(root / "poses" / "07.txt")[24:31]
    frames = [cv2.imread(str(root / "sequences" / "07" / "image_0" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE)
              for i in range(24, 31)]
    camera = Camera.from_kitti_calib(root / "sequences" / "07" / "calib.txt", frames[0].shape[1], frames[0].shape[0],
                                     "P0", "P1")
    mirror, backwards = Condition(mirrored=True), Condition(reversed=True)
    truth = {c: relative_poses(condition_poses(poses, c, camera.baseline)) for c in (Condition(), mirror, backwards)}
    flipped = [np.ascontiguousarray(f[:, ::-1]) for f in frames]
    for i in range(len(frames) - 1):
        plain = _flow_rotation(frames[i], frames[i + 1], camera)
        mirrored = _flow_rotation(flipped[i], flipped[i + 1], mirror_camera(camera))
        reversed_ = _flow_rotation(frames[-1 - i], frames[-2 - i], camera)
        assert _angle_deg(truth[Condition()][i][:3, :3]) > 2.0  # inside the turn
        assert _angle_deg(plain.T @ truth[Condition()][i][:3, :3]) < 0.3
        assert _angle_deg(mirrored.T @ truth[mirror][i][:3, :3]) < 0.3
        assert _angle_deg(mirrored.T @ truth[Condition()][i][:3, :3]) > 3.0  # the untransformed one is far off
        assert _angle_deg(reversed_.T @ truth[backwards][i][:3, :3]) < 0.3
        assert _angle_deg(reversed_.T @ truth[Condition()][-1 - i][:3, :3]) > 3.0


@pytest.fixture(scope="module")
def estimator():
    from egomotion.estimator_options import EstimatorOptions

    return EstimatorOptions(frontend="classical", size="448x128", motion_prior=False).build()


def _motions(estimator, sequence, pairs: int) -> list[np.ndarray]:
    frames = [sequence.frame(i) for i in range(pairs + 1)]
    return [estimator.step(a.left, a.right, b.left, sequence.camera).pose for a, b in zip(frames, frames[1:])]


def test_a_written_condition_of_the_sample_is_its_images_calibration_and_ground_truth(sample_root, tmp_path,
                                                                                     estimator):
    source = open_kitti_sequence(sample_root, "06").truncated(13)
    condition = Condition(2, mirrored=True, reversed=True)
    played = apply_condition(source, condition, tmp_path / "played")
    assert len(played) == 7 and played.frame_indices == list(range(7))
    assert played.camera == mirror_camera(source.camera)
    for j, i in enumerate([12, 10, 8, 6, 4, 2, 0]):  # pixel-exact: flipped, swapped, lossless
        a, b = source.frame(i), played.frame(j)
        assert np.array_equal(b.left, a.right[:, ::-1]) and np.array_equal(b.right, a.left[:, ::-1])
    np.testing.assert_allclose(played.gt_poses, condition_poses(source.gt_poses, condition, source.camera.baseline),
                               atol=1e-8)
    assert np.all(np.diff(played.timestamps) > 0)
    linked = apply_condition(source, Condition(3), tmp_path / "linked")
    assert all(p.is_symlink() for p in linked.left_paths + linked.right_paths)
    # the estimator drives the played sequence as its ground truth says: backwards, ~2 m a pair (its rotation
    # error at 448x128 without a prior, 0.1-0.26 degrees a pair, is the same on the clip as recorded)
    truth = relative_poses(played.gt_poses)
    for estimate, true in zip(_motions(estimator, played, 3), truth):
        assert true[2, 3] < -1.5 and estimate[2, 3] < -1.5
        assert np.linalg.norm(estimate[:3, 3] - true[:3, 3]) < 0.05 * np.linalg.norm(true[:3, 3])
        assert _angle_deg(estimate[:3, :3].T @ true[:3, :3]) < 0.35


def test_a_sequence_without_ground_truth_has_no_conditions(sample_root):
    source = open_kitti_sequence(sample_root, "06", ground_truth=False)
    with pytest.raises(ConditionError, match="need ground truth"):
        apply_condition(source, Condition(mirrored=True))


def test_the_mirrored_synthetic_turn_turns_the_other_way_exactly(tmp_path, estimator):
    from egomotion.data.synthetic import make_turning_scene, render_sequence

    rendered = render_sequence(4, 448, 128, seed=1, scene=make_turning_scene(1, frames_before_turn=-4.0))
    write_kitti_sequence(tmp_path / "turn", "00", ((f.left, f.right) for f in rendered), rendered[0].camera,
                         [f.pose_world for f in rendered], [0.1 * f.index for f in rendered])
    source = open_kitti_sequence(tmp_path / "turn", "00")
    for name in ("fx", "fy", "cx", "cy", "width", "height"):
        assert getattr(source.camera, name) == getattr(rendered[0].camera, name)
    assert source.camera.baseline == pytest.approx(rendered[0].camera.baseline, rel=1e-12)
    np.testing.assert_allclose(source.gt_poses, [f.pose_world for f in rendered], atol=1e-8)
    played = apply_condition(source, Condition(mirrored=True), tmp_path / "mirrored")
    truth = relative_poses(played.gt_poses)
    for estimate, true, original in zip(_motions(estimator, played, 3), truth, (f.pose for f in rendered)):
        assert _yaw_deg(original) > 3.0 and _yaw_deg(true) == pytest.approx(-_yaw_deg(original), abs=1e-6)
        assert _yaw_deg(estimate) == pytest.approx(_yaw_deg(true), abs=0.15)
        assert np.linalg.norm(estimate[:3, 3] - true[:3, 3]) < 0.05 * np.linalg.norm(true[:3, 3])


def test_the_writer_refuses_frames_poses_and_times_that_disagree(tmp_path):
    image = np.zeros((32, 48), np.uint8)
    camera = CAMERA.scaled(48, 32)
    with pytest.raises(KittiWriteError, match="3 poses for 2 frames"):
        write_kitti_sequence(tmp_path / "a", "00", [(image, image)] * 2, camera, np.tile(np.eye(4), (3, 1, 1)))
    with pytest.raises(KittiWriteError, match="not increasing"):
        write_kitti_sequence(tmp_path / "b", "00", [(image, image)] * 2, camera, None, [0.2, 0.1])
    with pytest.raises(KittiWriteError, match="float32"):
        write_kitti_sequence(tmp_path / "c", "00", [(image.astype(np.float32), image)] * 2, camera)
    assert mirror_images(np.arange(6).reshape(2, 3), np.zeros((2, 3)))[1].tolist() == [[2, 1, 0], [5, 4, 3]]
