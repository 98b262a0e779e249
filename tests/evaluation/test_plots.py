"""Trajectory plot and inlier overlays: valid PNGs of the expected size, the right pixels coloured."""
from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from egomotion.evaluation.plots import (
    INLIER_RGB,
    OUTLIER_RGB,
    inlier_overlay,
    plot_trajectory,
    save_inlier_overlay,
)
from egomotion.poses import read_kitti_poses

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_size(path) -> tuple[int, int]:
    """(width, height) from the PNG header; fails unless the file is a PNG."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_plot_trajectory_writes_a_640_px_png_with_and_without_gt(tmp_path, sample_root):
    gt = read_kitti_poses(sample_root / "poses/06.txt")
    est = gt.copy()
    est[:, 0, 3] += np.linspace(0, 2, len(gt))  # a visibly different estimate
    with_gt = plot_trajectory(tmp_path / "sub/with_gt.png", est, gt, title="sequence 06")
    alone = plot_trajectory(tmp_path / "alone.png", est[:, :3, :])
    for path in (with_gt, alone):
        assert _png_size(path) == (640, 640)
        image = cv2.imread(str(path))
        assert image is not None and image.shape == (640, 640, 3)
        assert image.std() > 5  # something was drawn
    # the ground-truth curve is drawn in black: the plot with GT has more dark pixels
    dark = [int((cv2.imread(str(p)).max(axis=2) < 60).sum()) for p in (with_gt, alone)]
    assert dark[0] > dark[1]


def test_plot_trajectory_rejects_nan_poses(tmp_path):
    est = np.tile(np.eye(4), (5, 1, 1))
    est[2, 0, 3] = np.nan
    with pytest.raises(ValueError, match="est"):
        plot_trajectory(tmp_path / "x.png", est)
    assert not (tmp_path / "x.png").exists()


def _blend(base: int, colour: tuple[int, int, int], alpha: float = 0.45) -> np.ndarray:
    return np.rint((1 - alpha) * base + alpha * np.asarray(colour, dtype=np.float64)).astype(np.uint8)


def test_overlay_colours_inliers_green_outliers_red_invalid_plain():
    image = np.full((40, 60), 100, dtype=np.uint8)
    rng = np.random.default_rng(0)
    mask = rng.random((20, 30)) < 0.5  # processing resolution: half the image
    valid = rng.random((20, 30)) < 0.8
    out = inlier_overlay(image, mask, valid)
    assert out.shape == (40, 60, 3) and out.dtype == np.uint8
    full_mask = np.kron(mask, np.ones((2, 2), dtype=bool))  # nearest upscale by 2 repeats each pixel
    full_valid = np.kron(valid, np.ones((2, 2), dtype=bool))
    assert np.all(out[full_valid & full_mask] == _blend(100, INLIER_RGB))
    assert np.all(out[full_valid & ~full_mask] == _blend(100, OUTLIER_RGB))
    assert np.all(out[~full_valid] == 100)
    green = out[full_valid & full_mask]
    assert np.all(green[:, 1] > green[:, 0]) and np.all(green[:, 1] > green[:, 2])


def test_overlay_of_colour_image_without_valid_mask_colours_every_pixel():
    image = np.zeros((8, 10, 3), dtype=np.uint8)
    image[..., 2] = 200
    mask = np.zeros((8, 10), dtype=bool)
    mask[:, :5] = True
    out = inlier_overlay(image, mask)
    assert np.all(out[:, :5, 1] > out[:, :5, 0])  # left half green-tinted
    assert np.all(out[:, 5:, 0] > out[:, 5:, 1])  # right half red-tinted
    assert np.array_equal(image[..., 2], np.full((8, 10), 200))  # input untouched


def test_overlay_nearest_resize_to_non_integer_size():
    image = np.full((7, 11), 50, dtype=np.uint8)
    mask = np.zeros((3, 4), dtype=bool)
    mask[0, 0] = True
    out = inlier_overlay(image, mask)
    assert out.shape == (7, 11, 3)
    assert tuple(out[0, 0]) == tuple(_blend(50, INLIER_RGB))  # top-left comes from mask[0, 0]
    assert tuple(out[6, 10]) == tuple(_blend(50, OUTLIER_RGB))


@pytest.mark.parametrize("image,mask,valid,match", [
    (np.zeros((4, 4), dtype=np.float32), np.zeros((4, 4), bool), None, "uint8"),
    (np.zeros((4, 4, 2), dtype=np.uint8), np.zeros((4, 4), bool), None, "HxW"),
    (np.zeros((4, 4), dtype=np.uint8), np.zeros((4,), bool), None, "2-D"),
    (np.zeros((4, 4), dtype=np.uint8), np.zeros((4, 4), bool), np.ones((2, 2), bool), "shape"),
    (np.zeros((4, 4), dtype=np.uint8), np.full((4, 4), np.nan), None, "NaN"),
])
def test_overlay_rejects_bad_input(image, mask, valid, match):
    with pytest.raises(ValueError, match=match):
        inlier_overlay(image, mask, valid)


def test_save_inlier_overlay_round_trips_losslessly(tmp_path):
    rng = np.random.default_rng(1)
    image = rng.integers(0, 255, size=(30, 50), dtype=np.uint8)
    mask = rng.random((15, 25)) < 0.3
    path = save_inlier_overlay(tmp_path / "o/inliers.png", image, mask)
    assert _png_size(path) == (50, 30)
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, inlier_overlay(image, mask))


def test_colour_depth_maps_near_red_far_blue_invalid_black():
    from egomotion.evaluation.plots import DEPTH_VIEW_MAX_M, colour_depth, depth_colour_table

    depth = np.array([[0.5, DEPTH_VIEW_MAX_M / 2, DEPTH_VIEW_MAX_M * 3, 0.0, np.nan, np.inf]])
    rgb = colour_depth(depth)
    assert rgb.shape == (1, 6, 3) and rgb.dtype == np.uint8
    near, middle, far = rgb[0, 0].astype(int), rgb[0, 1], rgb[0, 2].astype(int)
    assert near[0] > 100 and near[0] > near[2]  # red end
    assert far[2] > far[0]  # blue end; beyond the range is drawn as the range's end
    np.testing.assert_array_equal(far, depth_colour_table()[255])
    np.testing.assert_array_equal(middle, depth_colour_table()[128])
    assert not rgb[0, 3:].any()  # 0, NaN, inf: no depth, black
    with pytest.raises(ValueError, match="2-D"):
        colour_depth(np.zeros(4))
