"""The classical front end (StereoSGBM + DIS) on real data with ground truth, and its input checks.

Bounds were set from measurement with margin (docs/classical-frontend.md lists the measured values).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from egomotion.camera import Camera
from egomotion.frontends import make_frontend
from egomotion.frontends.base import Frontend
from egomotion.frontends.classical import ClassicalConfig, ClassicalFrontend
from egomotion.images import ImageError, read_image, resize, to_gray


def read_flo(path: Path) -> np.ndarray:
    """Middlebury .flo (magic 202021.25, width, height, then HxWx2 float32)."""
    with open(path, "rb") as handle:
        magic = np.fromfile(handle, np.float32, 1)[0]
        assert magic == np.float32(202021.25), f"{path} is not a .flo file"
        width, height = np.fromfile(handle, np.int32, 2)
        return np.fromfile(handle, np.float32, width * height * 2).reshape(height, width, 2)


def dummy_camera(width: int, height: int) -> Camera:
    return Camera(fx=0.8 * width, fy=0.8 * width, cx=width / 2, cy=height / 2, baseline=0.5, width=width, height=height)


@pytest.fixture(scope="module")
def frontend() -> ClassicalFrontend:
    return ClassicalFrontend()


def test_it_is_a_frontend(frontend):
    assert isinstance(frontend, Frontend)
    assert frontend.name == "classical"
    assert isinstance(make_frontend("classical"), ClassicalFrontend)


def test_model_id_encodes_the_parameters():
    ids = {ClassicalFrontend().model_id, ClassicalFrontend(block_size=7).model_id,
           ClassicalFrontend(fb_threshold=0).model_id, ClassicalFrontend(dis_preset="fast").model_id,
           ClassicalFrontend(fb_patch_stride=None).model_id, ClassicalFrontend(guided_flow_margin=None).model_id}
    assert len(ids) == 6


def test_bad_parameters_are_rejected():
    with pytest.raises(ValueError, match="block_size"):
        ClassicalConfig(block_size=4)
    with pytest.raises(ValueError, match="preset"):
        ClassicalConfig(dis_preset="slowest")
    with pytest.raises(ValueError, match="fb_patch_stride"):
        ClassicalConfig(fb_patch_stride=0)
    with pytest.raises(ValueError, match="guided_flow_margin"):
        ClassicalConfig(guided_flow_margin=-1)


@pytest.mark.parametrize("max_width, max_median, max_bad", [(None, 0.3, 0.10), (640, 0.45, 0.13)])
def test_motorcycle_disparity_against_ground_truth(shared_data, max_width, max_median, max_bad):
    """SGBM on the full images, and (the default past 640 px) on the halved ones brought back: the speed costs
    sub-pixel precision. Measured at 741x500: coverage 0.914 / 0.915, median 0.17 / 0.32 px, >2 px on 6.3 / 9.5 %."""
    folder = shared_data / "middlebury2014_motorcycle_quarter"
    left = to_gray(read_image(folder / "motorcycle_left.png"))
    right = to_gray(read_image(folder / "motorcycle_right.png"))
    gt = np.load(folder / "motorcycle_disp.npz")["arr_0"]
    frontend = ClassicalFrontend(disparity_max_width=max_width)
    assert frontend.disparity_scale(left.shape[1]) == (0 if max_width is None else 1)
    disparity, valid = frontend.disparity(left, right)
    assert disparity.dtype == np.float32 and disparity.shape == gt.shape
    assert np.all(disparity[~valid] == 0) and np.all(disparity[valid] > 0)
    known = np.isfinite(gt)
    both = known & valid
    error = np.abs(disparity - gt)[both]
    assert both.sum() / known.sum() > 0.85
    assert np.median(error) < max_median
    assert np.mean(error > 2.0) < max_bad


@pytest.mark.parametrize("scene, max_epe", [("RubberWhale", 0.25), ("Grove3", 0.7)])
def test_middlebury_flow_against_ground_truth(shared_data, frontend, scene, max_epe):
    folder = shared_data / "middlebury_flow_other_gt"
    first = read_image(folder / "other-data" / scene / "frame10.png")
    second = read_image(folder / "other-data" / scene / "frame11.png")
    gt = read_flo(folder / "other-gt-flow" / scene / "flow10.flo")
    known = np.all(np.abs(gt) < 1e9, axis=2)
    height, width = first.shape[:2]
    # Through predict (RGB input); the "right" image is irrelevant to the flow.
    out = frontend.predict(first, first, second, dummy_camera(width, height))
    assert out.flow.shape == (height, width, 2) and out.flow.dtype == np.float32
    usable = known & out.flow_valid
    inside = known & frontend.border_mask(height, width)
    epe = np.linalg.norm(out.flow - gt, axis=2)
    # measured (valid pixels): RubberWhale 0.11 px, Grove3 0.39 px; coverage inside the border 0.97 / 0.87
    assert epe[usable].mean() < max_epe
    assert usable.sum() / inside.sum() > 0.8
    # the forward-backward check keeps the better pixels
    assert epe[usable].mean() <= epe[known].mean()


@pytest.mark.parametrize("size, max_median_epe", [((448, 128), 0.6), (None, 1.4)])
def test_kitti_frame_at_both_sizes(sample_root, frontend, size, max_median_epe):
    from egomotion.data.kitti import open_kitti_sequence

    sequence = open_kitti_sequence(sample_root, "06")
    camera = sequence.camera if size is None else sequence.camera.scaled(*size)
    a, b = sequence.frame(30), sequence.frame(31)
    images = [img if size is None else resize(img, *size) for img in (a.left, a.right, b.left)]
    out = frontend.predict(*images, camera)
    valid = out.valid_mask()
    # native: the maps come at the front end's working size (maps_at_working_size), in its pixels
    width, height = frontend.map_size(*camera.size)
    assert out.disparity.shape == out.flow.shape[:2] == (height, width)
    assert (width < camera.width) == (size is None)
    max_median_epe *= width / camera.width
    camera = camera.scaled(width, height)
    assert {"disparity", "flow"} <= set(out.timings_ms)
    assert valid.mean() > 0.18  # measured 0.26 at 448x128 (the 5 % border takes a quarter of the image)
    # Ground-truth motion: ~1.2 m forward. The rigid flow it implies from our disparity agrees with DIS.
    T = np.linalg.inv(sequence.gt_poses[0]) @ sequence.gt_poses[1]
    v, u = np.nonzero(valid)
    z = camera.fx * camera.baseline / out.disparity[v, u]
    points = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], axis=1)
    moved = (points - T[:3, 3]) @ T[:3, :3]  # in camera t+1
    predicted = np.stack([camera.fx * moved[:, 0] / moved[:, 2] + camera.cx - u,
                          camera.fy * moved[:, 1] / moved[:, 2] + camera.cy - v], axis=1)
    epe = np.linalg.norm(predicted - out.flow[v, u], axis=1)
    # measured over pairs 20-47: median 0.25-0.34 px at 448x128, 0.57-0.80 px native (pair 30: 0.28 / 0.67);
    # the first ~10 pairs of the extract agree less with the ground truth (0.5-0.9 / 1.5-2.3 px) for any method
    assert np.median(epe) < max_median_epe


def test_grey_and_rgb_give_the_same_result(sample_root, frontend):
    left = read_image(sample_root / "sequences/06/image_0/000000.png")
    right = read_image(sample_root / "sequences/06/image_1/000000.png")
    nxt = read_image(sample_root / "sequences/06/image_0/000001.png")
    left, right, nxt = (resize(i, 448, 128) for i in (left, right, nxt))
    camera = dummy_camera(448, 128)
    grey = frontend.predict(left, right, nxt, camera)
    rgb = frontend.predict(*(np.repeat(i[:, :, None], 3, axis=2) for i in (left, right, nxt)), camera)
    np.testing.assert_array_equal(grey.disparity, rgb.disparity)
    np.testing.assert_array_equal(grey.flow, rgb.flow)


def test_concurrent_stages_give_the_sequential_result(sample_root):
    """SGBM, forward and backward DIS on three threads (the default) change nothing in the output."""
    left = read_image(sample_root / "sequences/06/image_0/000000.png")
    right = read_image(sample_root / "sequences/06/image_1/000000.png")
    nxt = read_image(sample_root / "sequences/06/image_0/000001.png")
    camera = dummy_camera(left.shape[1], left.shape[0])
    concurrent = ClassicalFrontend().predict(left, right, nxt, camera)
    sequential = ClassicalFrontend(concurrent=False).predict(left, right, nxt, camera)
    for name in ("flow", "disparity", "flow_valid", "disparity_valid"):
        np.testing.assert_array_equal(getattr(concurrent, name), getattr(sequential, name))



def test_backward_patch_stride_changes_only_the_check(sample_root):
    """``fb_patch_stride`` sets the backward DIS pass alone: the flow is the preset's, and only the
    forward-backward check (the validity) may differ, for a similar share of valid pixels."""
    left = resize(read_image(sample_root / "sequences/06/image_0/000000.png"), 448, 128)
    right = resize(read_image(sample_root / "sequences/06/image_1/000000.png"), 448, 128)
    nxt = resize(read_image(sample_root / "sequences/06/image_0/000001.png"), 448, 128)
    camera = dummy_camera(448, 128)
    strided = ClassicalFrontend(fb_patch_stride=6).predict(left, right, nxt, camera)
    preset = ClassicalFrontend(fb_patch_stride=None).predict(left, right, nxt, camera)
    np.testing.assert_array_equal(strided.flow, preset.flow)
    np.testing.assert_array_equal(strided.disparity, preset.disparity)
    assert bool((strided.flow_valid != preset.flow_valid).any())  # the stride took effect
    assert abs(float(strided.flow_valid.mean()) - float(preset.flow_valid.mean())) < 0.05


def test_native_size_keeps_the_preset_backward_pass_and_the_whole_image(sample_root):
    """At native size DIS's finest level is halved: ``fb_patch_stride`` and the guided crop do not apply there."""
    left = read_image(sample_root / "sequences/06/image_0/000000.png")
    right = read_image(sample_root / "sequences/06/image_1/000000.png")
    nxt = read_image(sample_root / "sequences/06/image_0/000001.png")
    height, width = left.shape[:2]
    camera = dummy_camera(width, height)
    default, preset = ClassicalFrontend(), ClassicalFrontend(fb_patch_stride=None, guided_flow_margin=None)
    assert default.dis_finest_scale(width) == 1
    assert default.flow_region(height, width, guided=True) == (slice(0, height), slice(0, width))
    prior = np.eye(4)
    prior[2, 3] = 0.8
    for guide in (None, prior):
        ours = default.predict(left, right, nxt, camera, motion_prior=guide)
        theirs = preset.predict(left, right, nxt, camera, motion_prior=guide)
        np.testing.assert_array_equal(ours.flow, theirs.flow)
        np.testing.assert_array_equal(ours.flow_valid, theirs.flow_valid)

def test_native_maps_at_the_working_size_give_the_full_size_motion(sample_root):
    """At native size SGBM and DIS both work on halved images: the maps stay at that size and the geometry runs
    there, and the estimator's motion is that of full-size maps, with its maps at the processing size."""
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.estimator import Estimator, EstimatorConfig

    sequence = open_kitti_sequence(sample_root, "06")
    frames = [sequence.frame(i) for i in (30, 31)]
    motions = {}
    for working in (True, False):
        estimator = Estimator(ClassicalFrontend(maps_at_working_size=working), EstimatorConfig(size=None))
        motions[working] = estimator.step(frames[0].left, frames[0].right, frames[1].left, sequence.camera)
    for motion in motions.values():
        assert motion.ok
        for name in ("inlier_mask", "depth", "valid_mask"):
            assert getattr(motion, name).shape == (sequence.camera.height, sequence.camera.width), name
    truth = np.linalg.inv(sequence.gt_poses[30]) @ sequence.gt_poses[31]
    step = float(np.linalg.norm(truth[:3, 3]))
    for motion in motions.values():  # each within 3 % of the true ~1.2 m step
        assert np.linalg.norm(motion.pose[:3, 3] - truth[:3, 3]) < 0.03 * step
    assert np.linalg.norm(motions[True].pose[:3, 3] - motions[False].pose[:3, 3]) < 0.01 * step
    depth, inliers = motions[True].depth, motions[True].inlier_mask
    assert inliers.mean() > 0.15 and (depth[inliers] > 0).all()  # the upsampled maps still agree with each other


def test_bad_input_raises_a_clear_image_error(frontend):
    camera = dummy_camera(64, 48)
    good = np.random.default_rng(0).integers(0, 255, (48, 64), dtype=np.uint8)
    with pytest.raises(ImageError, match="differ in size"):
        frontend.predict(good, good[:, :60], good, camera)
    nan_image = good.astype(np.float32) / 255.0
    nan_image[3, 4] = np.nan
    with pytest.raises(ImageError, match="right_t.*NaN"):
        frontend.predict(good, nan_image, good, camera)
    with pytest.raises(ImageError, match="camera"):
        frontend.predict(good, good, good, dummy_camera(80, 48))
    with pytest.raises(ImageError, match="left_t1"):
        frontend.predict(good, good, np.zeros((48, 64, 2), dtype=np.uint8), camera)


def test_synthetic_scene_against_ground_truth(frontend):
    from egomotion.data.synthetic import render_sequence

    first, second = render_sequence(2, 448, 128, seed=0)
    out = frontend.predict(first.left, first.right, second.left, first.camera)
    static = ~first.moving_mask
    disparity_ok = out.disparity_valid & first.disparity_valid & static
    flow_ok = out.flow_valid & first.flow_valid & static
    disparity_error = np.abs(out.disparity - first.disparity)[disparity_ok]
    flow_error = np.linalg.norm(out.flow - first.flow, axis=2)[flow_ok]
    # measured: disparity median 0.17 px (90 % under 0.69, coverage 0.90), flow median 0.34 px (90 % under
    # 0.84, coverage 0.36 of the ground truth's valid pixels: the border and the forward-backward check)
    assert disparity_ok.sum() / first.disparity_valid.sum() > 0.8
    assert np.median(disparity_error) < 0.3 and np.percentile(disparity_error, 90) < 1.2
    assert flow_ok.sum() / first.flow_valid.sum() > 0.25
    assert np.median(flow_error) < 0.6 and np.percentile(flow_error, 90) < 1.5
