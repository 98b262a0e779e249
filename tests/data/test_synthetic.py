"""Synthetic scenes: ground truth agrees with the images and the poses; OpenCV stereo and flow work on them."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from egomotion.data.synthetic import make_following_scene, make_scene, render_sequence


@pytest.fixture(scope="module")
def frames():
    return render_sequence(3, 448, 128, seed=7)


def _sample(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return cv2.remap(image.astype(np.float32), u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR)


def test_frames_have_the_documented_fields(frames):
    f = frames[0]
    assert f.left.shape == f.right.shape == (128, 448) and f.left.dtype == np.uint8
    assert f.flow.shape == (128, 448, 2) and f.flow.dtype == np.float32
    assert f.disparity.dtype == np.float32 and f.depth.dtype == np.float32
    for mask in (f.flow_valid, f.disparity_valid, f.moving_mask):
        assert mask.dtype == bool and mask.shape == (128, 448)
    assert f.camera.size == (448, 128) and f.camera.fx != f.camera.fy
    seen = f.depth > 0
    np.testing.assert_allclose(f.disparity[seen], f.camera.fx * f.camera.baseline / f.depth[seen], rtol=1e-5)
    assert 0.5 < f.flow_valid.mean() and 0.7 < f.disparity_valid.mean()
    assert 0.02 < f.moving_mask.mean() < 0.3
    assert f.left.std() > 20  # textured, not flat
    # KITTI-like motion: ~1 m forward per frame, small rotation
    assert 0.8 < f.pose[2, 3] < 1.2
    assert np.degrees(np.arccos((np.trace(f.pose[:3, :3]) - 1) / 2)) < 2.0


def test_rendering_is_deterministic_in_the_seed():
    a = render_sequence(1, 96, 32, seed=11)[0]
    b = render_sequence(1, 96, 32, seed=11)[0]
    c = render_sequence(1, 96, 32, seed=12)[0]
    assert np.array_equal(a.left, b.left) and np.array_equal(a.flow, b.flow)
    assert not np.array_equal(a.left, c.left)
    with pytest.raises(ValueError, match="n_frames"):
        render_sequence(0)


def test_poses_chain_and_object_motion_is_rigid(frames):
    for f, g in zip(frames, frames[1:]):
        np.testing.assert_allclose(f.pose_world @ f.pose, g.pose_world, atol=1e-12)
        R = f.object_motion[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(frames[0].pose_world, np.eye(4), atol=1e-12)


def test_disparity_matches_the_stereo_pair(frames):
    # left(u, v) == right(u - d, v) on the pixels the right camera sees
    for f in frames:
        h, w = f.disparity.shape
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        warped = _sample(f.right, u - f.disparity, v)
        inside = f.disparity_valid & (u - f.disparity >= 1)
        err = np.abs(warped - f.left)[inside]
        assert np.median(err) < 2.0 and np.mean(err < 8) > 0.95
        # the wrong disparity does not fit: the check has power
        shifted = np.abs(_sample(f.right, u - f.disparity - 2.0, v) - f.left)[inside]
        assert np.median(shifted) > 3 * np.median(err)


def test_flow_matches_the_next_image_and_the_static_world_follows_the_pose(frames):
    for f, g in zip(frames, frames[1:]):
        h, w = f.disparity.shape
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        warped = _sample(g.left, u + f.flow[..., 0], v + f.flow[..., 1])
        err = np.abs(warped - f.left)[f.flow_valid]
        assert np.median(err) < 2.0 and np.mean(err < 8) > 0.95
        # static pixels: flow is the rigid reprojection with T(t->t+1); van pixels: it is not
        cam = f.camera
        z = f.depth.astype(np.float64)
        X = np.stack(((u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z), axis=-1)
        R, t = f.pose[:3, :3], f.pose[:3, 3]
        Xp = (X - t) @ R
        rigid = np.stack((cam.fx * Xp[..., 0] / Xp[..., 2] + cam.cx - u, cam.fy * Xp[..., 1] / Xp[..., 2] + cam.cy - v), -1)
        diff = np.linalg.norm(rigid - f.flow, axis=-1)
        static = f.flow_valid & ~f.moving_mask
        assert diff[static].max() < 1e-3
        van = f.flow_valid & f.moving_mask
        assert van.sum() > 500 and np.mean(diff[van] > 1.0) > 0.9


def test_opencv_sgbm_and_dis_work_on_the_renders(frames):
    f, g = frames[0], frames[1]
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=64, blockSize=5, P1=8 * 25, P2=32 * 25,
                                 uniquenessRatio=5, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disparity = sgbm.compute(f.left, f.right).astype(np.float32) / 16.0
    matched = f.disparity_valid & (disparity > 0)
    assert matched.sum() > 0.8 * f.disparity_valid.sum()
    assert np.mean(np.abs(disparity - f.disparity)[matched] < 1.0) > 0.9
    flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(f.left, g.left, None)
    epe = np.linalg.norm(flow - f.flow, axis=-1)[f.flow_valid]
    assert np.median(epe) < 1.0


def test_scene_has_an_independent_mover():
    scene = make_scene(0)
    a, b = scene.van_pose(0), scene.van_pose(1)
    cam_a, cam_b = scene.camera_pose(0), scene.camera_pose(1)
    # the van's motion differs from the rig's
    assert np.linalg.norm((b[:3, 3] - a[:3, 3]) - (cam_b[:3, 3] - cam_a[:3, 3])) > 0.2


def test_the_following_scene_puts_a_truck_ahead_whose_image_moves_far_less_than_the_world():
    frames = render_sequence(2, 448, 128, seed=0, scene=make_following_scene(0, weave=0.0))
    f = frames[0]
    assert 0.25 < f.moving_mask.mean() < 0.45  # a lead vehicle filling about a third of the frame
    speed = np.linalg.norm(f.flow, axis=-1)
    static = f.flow_valid & ~f.moving_mask
    truck = f.flow_valid & f.moving_mask
    # it drives at the rig's speed: what moves it in the image is the rig's sway and yaw (measured: 0.28 of the
    # world's median flow)
    assert np.median(speed[truck]) < 0.5 * np.median(speed[static])
