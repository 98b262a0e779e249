"""Depth / disparity metrics on the real Middlebury Motorcycle pair (SGBM against structured-light GT,
depth with its doffs), known perturbations, ``egomotion eval depth``, and the Eigen split helpers."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from egomotion.cli import main
from egomotion.data.eigen import (
    EIGEN_TEST_FILES,
    EigenSplitError,
    RawFrame,
    excluded_raw_frames,
    load_gt_depths,
    read_split_file,
    velodyne_depth_map,
    write_gt_depths,
)
from egomotion.evaluation.depth import (
    depth_errors,
    disparity_errors,
    disparity_to_depth,
    garg_crop_mask,
    mean_depth_errors,
)
from egomotion.evaluation.flow import fill_invalid

F, CX, CY, DOFFS, B = 994.978, 311.193, 254.877, 31.086, 0.193001  # PROVENANCE.md, down-sampled by 4


@pytest.fixture(scope="module")
def motorcycle(shared_data):
    """(SGBM disparity, holes filled; GT disparity with NaN where there is no GT)."""
    root = shared_data / "middlebury2014_motorcycle_quarter"
    left = cv2.imread(str(root / "motorcycle_left.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(root / "motorcycle_right.png"), cv2.IMREAD_GRAYSCALE)
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=64, blockSize=5, P1=8 * 25, P2=32 * 25,
                                 uniquenessRatio=10, mode=cv2.StereoSGBM_MODE_SGBM_3WAY)
    disp = sgbm.compute(left, right).astype(np.float32) / 16.0
    pred = fill_invalid(disp, disp > 0)
    with np.load(root / "motorcycle_disp.npz") as archive:
        gt = archive["arr_0"].astype(np.float64)
    gt[~np.isfinite(gt)] = np.nan
    return pred.astype(np.float64), gt


def plain_depth_metrics(pred, gt, cap, crop=None):
    sel = np.isfinite(gt) & (gt > 1e-3) & (gt < cap)
    if crop is not None:
        sel &= crop
    g = gt[sel]
    p = np.minimum(np.maximum(pred[sel], 1e-3), cap)
    thresh = np.maximum(g / p, p / g)
    return {
        "abs_rel": np.mean(np.abs(g - p) / g), "sq_rel": np.mean((g - p) ** 2 / g),
        "rmse": np.sqrt(np.mean((g - p) ** 2)), "rmse_log": np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
        "a1": np.mean(thresh < 1.25), "a2": np.mean(thresh < 1.25**2), "a3": np.mean(thresh < 1.25**3),
        "pixels": int(sel.sum()),
    }


def test_disparity_epe_and_d1_of_sgbm_match_plain_numpy(motorcycle):
    pred, gt = motorcycle
    ours = disparity_errors(pred, gt)
    valid = np.isfinite(gt)
    err = np.abs(pred[valid] - gt[valid])
    assert ours.pixels == int(valid.sum())
    assert abs(ours.epe - err.mean()) < 1e-6
    assert abs(ours.d1_percent - 100 * np.mean((err > 3) & (err / gt[valid] > 0.05))) < 1e-6
    assert ours.epe < disparity_errors(np.zeros_like(gt), gt).epe  # SGBM is far better than nothing
    assert ours.epe < 3.0  # and the sign convention (left[x] <-> right[x - d]) is the GT's


def test_depth_with_doffs_matches_plain_numpy(motorcycle):
    pred_disp, gt_disp = motorcycle
    gt_depth = disparity_to_depth(np.nan_to_num(gt_disp), F, B, DOFFS)
    pred_depth = disparity_to_depth(pred_disp, F, B, DOFFS)
    valid = np.isfinite(gt_disp)
    np.testing.assert_allclose(gt_depth[valid], B * F / (gt_disp[valid] + DOFFS), rtol=1e-12)
    assert np.all(gt_depth[~valid] == 0)
    assert 2.0 < gt_depth[valid].min() and gt_depth[valid].max() < 5.1  # 2.1-5.0 m, an indoor scene
    for crop_name, crop in ((None, None), ("garg", garg_crop_mask(*gt_depth.shape))):
        ours = depth_errors(pred_depth, gt_depth, max_depth=80.0, crop=crop_name)
        plain = plain_depth_metrics(pred_depth, np.where(valid, gt_depth, np.nan), 80.0, crop)
        assert ours.pixels == plain["pixels"]
        for key in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"):
            assert abs(getattr(ours, key) - plain[key]) < 1e-6, (crop_name, key)
    # Forgetting doffs inflates the depth (d = 7 px would be 27 m instead of 5 m): the errors show it.
    wrong = depth_errors(disparity_to_depth(pred_disp, F, B), gt_depth, crop=None)
    assert wrong.abs_rel > 5 * depth_errors(pred_depth, gt_depth, crop=None).abs_rel


def test_known_perturbations(motorcycle):
    _, gt_disp = motorcycle
    shifted = disparity_errors(np.nan_to_num(gt_disp) + 2.0, gt_disp)
    assert abs(shifted.epe - 2.0) < 1e-9 and shifted.d1_percent == 0.0  # 2 px < 3 px
    far = disparity_errors(np.nan_to_num(gt_disp) + 4.0, gt_disp)
    assert abs(far.epe - 4.0) < 1e-9 and far.d1_percent == 100.0  # 4 px > 3 px and > 5 % of <= 60 px
    gt_depth = disparity_to_depth(np.nan_to_num(gt_disp), F, B, DOFFS)
    scaled = depth_errors(1.1 * gt_depth, gt_depth, crop=None)
    assert abs(scaled.abs_rel - 0.1) < 1e-9 and abs(scaled.rmse_log - np.log(1.1)) < 1e-9
    assert scaled.a1 == 1.0
    assert depth_errors(3.0 * gt_depth, gt_depth, crop=None).a1 == 0.0
    medianed = depth_errors(3.0 * gt_depth, gt_depth, crop=None, median_scaling=True)
    assert medianed.abs_rel < 1e-12  # only for monocular baselines; stereo stays metric by default


def test_caps_and_crop():
    gt = np.full((375, 1242), 30.0)
    gt[:, :600] = 70.0
    pred = gt * 1.2
    assert depth_errors(pred, gt, max_depth=50.0, crop=None).pixels == 375 * 642
    assert depth_errors(pred, gt, max_depth=80.0, crop=None).pixels == 375 * 1242
    mask = garg_crop_mask(375, 1242)
    rows, cols = np.nonzero(mask)
    assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (153, 371, 44, 1197)
    # Predictions are clipped to the cap: 70 m * 1.2 = 84 m counts as 80 m.
    far_only = depth_errors(pred, np.where(gt > 50, gt, 0.0), max_depth=80.0, crop=None)
    assert abs(far_only.abs_rel - 10.0 / 70.0) < 1e-12
    assert depth_errors(pred, np.zeros_like(gt)).pixels == 0
    near = np.full((375, 1242), 30.0)
    mean = mean_depth_errors([depth_errors(1.2 * near, near), depth_errors(near, near)])  # 0.2 and 0
    assert mean.abs_rel == pytest.approx(0.1) and mean.images == 2


def test_eval_depth_command_on_motorcycle(motorcycle, tmp_path, shared_data, capsys):
    pred_disp, gt_disp = motorcycle
    np.save(tmp_path / "pred.npy", pred_disp)
    gt_file = shared_data / "middlebury2014_motorcycle_quarter" / "motorcycle_disp.npz"
    args = ["eval", "depth", "--pred", str(tmp_path / "pred.npy"), "--gt", str(gt_file), "--pred-kind", "disparity",
            "--gt-kind", "disparity", "--focal", str(F), "--baseline", str(B), "--doffs", str(DOFFS),
            "--crop", "none", "--cap", "80"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    gt_depth = disparity_to_depth(np.nan_to_num(gt_disp), F, B, DOFFS)
    want = depth_errors(disparity_to_depth(pred_disp, F, B, DOFFS), gt_depth, crop=None)
    got = out["depth"]["nocrop_cap80"]
    for key in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "pixels"):
        assert abs(got[key] - getattr(want, key)) < 1e-9, key
    want_disp = disparity_errors(pred_disp, gt_disp)
    assert abs(out["disparity"]["all"]["epe"] - want_disp.epe) < 1e-9
    assert abs(out["disparity"]["all"]["d1_percent"] - want_disp.d1_percent) < 1e-9
    assert out["conversion"]["doffs"] == DOFFS
    # Without --focal, a non-KITTI width is refused with a message that says what to give.
    assert main(args[:8] + ["--crop", "none"]) == 2
    assert "--focal" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------- Eigen


def test_eigen_split_and_exclusion_lists():
    frames = read_split_file(EIGEN_TEST_FILES)
    assert len(frames) == 697 and len({f.drive for f in frames}) == 28
    assert all(f.camera == 2 for f in frames)
    assert frames[0] == RawFrame("2011_09_26/2011_09_26_drive_0002_sync", 69, 2)
    excluded = excluded_raw_frames()
    assert ("2011_09_26/2011_09_26_drive_0002_sync", 69) in excluded
    # KITTI 2015 training image 000010 is raw 2011_09_26_drive_0009 frame 384 (and 385 for _11).
    assert {("2011_09_26/2011_09_26_drive_0009_sync", 384), ("2011_09_26/2011_09_26_drive_0009_sync", 385)} <= excluded
    assert len(excluded_raw_frames(["kitti_2015_training"])) == 284
    with pytest.raises(EigenSplitError, match="unknown exclusion list"):
        excluded_raw_frames(["nope"])


def _write_raw_fixture(root, points):
    date = root / "2011_09_26"
    date.mkdir(parents=True)
    (date / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\nR_rect_00: 1 0 0 0 1 0 0 0 1\n"
        "P_rect_02: 700 0 50.2 0 0 700 30.4 0 0 0 1 0\nS_rect_02: 100 60\n")
    # velodyne (x forward, y left, z up) -> camera (x right, y down, z forward)
    (date / "calib_velo_to_cam.txt").write_text("calib_time: x\nR: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\n")
    velo = date / "2011_09_26_drive_0001_sync" / "velodyne_points" / "data"
    velo.mkdir(parents=True)
    np.asarray(points, dtype=np.float32).tofile(velo / "0000000005.bin")
    return RawFrame("2011_09_26/2011_09_26_drive_0001_sync", 5, 2)


def test_velodyne_projection_keeps_the_nearest_point_per_pixel(tmp_path):
    points = [[10.0, 0.0, 0.0, 1.0],  # straight ahead: pixel (cx, cy), depth 10
              [20.0, 0.0, 0.0, 1.0],  # behind it on the same ray: dropped, the nearer point wins
              [70.0, -1.0, 0.5, 1.0],  # right and up: u = cx + 700 * 1 / 70, v = cy - 700 * 0.5 / 70
              [-5.0, 0.0, 0.0, 1.0],  # behind the scanner
              [1.0, -5.0, 0.0, 1.0]]  # far outside the image
    frame = _write_raw_fixture(tmp_path, points)
    depth = velodyne_depth_map(tmp_path, frame)
    assert depth.shape == (60, 100)
    # The devkit's pixel coordinates are 1-based: round(u) - 1.
    assert depth[round(30.4) - 1, round(50.2) - 1] == 10.0
    assert depth[round(30.4 - 5.0) - 1, round(50.2 + 10.0) - 1] == pytest.approx(70.0)
    assert np.count_nonzero(depth) == 2


def test_gt_depth_files_round_trip_and_pickle_is_opt_in(tmp_path):
    maps = [np.random.default_rng(0).random((5, 7)), np.ones((4, 6))]
    write_gt_depths(tmp_path / "gt.npz", maps)
    back = load_gt_depths(tmp_path / "gt.npz")
    assert [m.shape for m in back] == [(5, 7), (4, 6)]
    np.testing.assert_array_equal(back[0], maps[0].astype(np.float32))
    ragged = np.empty(2, dtype=object)
    ragged[0], ragged[1] = maps
    np.savez(tmp_path / "monodepth.npz", data=ragged)
    with pytest.raises(EigenSplitError, match="pickle"):
        load_gt_depths(tmp_path / "monodepth.npz")
    assert len(load_gt_depths(tmp_path / "monodepth.npz", allow_pickle=True)) == 2


def test_classical_front_end_disparity_scored_like_plain_numpy(shared_data):
    """The project's own SGBM front end on Motorcycle: D1 / EPE over the pixels it marks valid."""
    classical = pytest.importorskip("egomotion.frontends.classical")
    from egomotion.camera import Camera
    from egomotion.images import read_image

    root = shared_data / "middlebury2014_motorcycle_quarter"
    left, right = read_image(root / "motorcycle_left.png"), read_image(root / "motorcycle_right.png")
    camera = Camera(F, F, CX, CY, B, left.shape[1], left.shape[0])
    # maps at the image's size (741 px wide is past the front end's 640 px working width)
    out = classical.ClassicalFrontend(maps_at_working_size=False).predict(left, right, left, camera)
    pred_valid = out.valid_mask()
    with np.load(root / "motorcycle_disp.npz") as archive:
        gt = archive["arr_0"].astype(np.float64)
    ours = disparity_errors(out.disparity, np.where(np.isfinite(gt), gt, 0.0), pred_valid)
    sel = pred_valid & np.isfinite(gt)
    err = np.abs(out.disparity[sel].astype(np.float64) - gt[sel])
    assert ours.pixels == int(sel.sum()) > 0.5 * gt.size
    assert abs(ours.epe - err.mean()) < 1e-6
    assert abs(ours.d1_percent - 100 * np.mean((err > 3) & (err > 0.05 * gt[sel]))) < 1e-6
