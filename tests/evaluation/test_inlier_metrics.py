"""Inlier-restricted metrics: an all-ones mask gives exactly the full metric, masked-out pixels are
ignored whatever their values, the inlier fraction is the share of evaluated pixels, and
``egomotion eval inliers`` reports the same numbers."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from egomotion.cli import main
from egomotion.data.flo import read_flo
from egomotion.evaluation.depth import depth_errors, depth_selection, disparity_errors, disparity_to_depth
from egomotion.evaluation.flow import fill_invalid, flow_errors
from egomotion.evaluation.inliers import (
    depth_with_inliers,
    disparity_with_inliers,
    flow_with_inliers,
    inlier_fraction,
    resize_mask,
)
from egomotion.evaluation.prediction_files import write_mask
from egomotion.evaluation.scoring import FlowTally

F, DOFFS, B = 994.978, 31.086, 0.193001


@pytest.fixture(scope="module")
def hydrangea(shared_data):
    root = shared_data / "middlebury_flow_other_gt"
    f0 = cv2.imread(str(root / "other-data" / "Hydrangea" / "frame10.png"), cv2.IMREAD_GRAYSCALE)
    f1 = cv2.imread(str(root / "other-data" / "Hydrangea" / "frame11.png"), cv2.IMREAD_GRAYSCALE)
    gt, valid = read_flo(root / "other-gt-flow" / "Hydrangea" / "flow10.flo")
    pred = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST).calc(f0, f1, None)
    return pred, gt, valid


@pytest.fixture(scope="module")
def motorcycle(shared_data):
    root = shared_data / "middlebury2014_motorcycle_quarter"
    left = cv2.imread(str(root / "motorcycle_left.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(root / "motorcycle_right.png"), cv2.IMREAD_GRAYSCALE)
    disp = cv2.StereoSGBM_create(0, 64, 5, P1=200, P2=800).compute(left, right).astype(np.float32) / 16
    with np.load(root / "motorcycle_disp.npz") as archive:
        gt = archive["arr_0"].astype(np.float64)
    gt[~np.isfinite(gt)] = np.nan
    return fill_invalid(disp, disp > 0).astype(np.float64), gt


def _random_mask(shape, share, seed=3):
    return np.random.default_rng(seed).random(shape) < share


def test_flow_all_ones_mask_equals_full_metric(hydrangea):
    pred, gt, valid = hydrangea
    result = flow_with_inliers(pred, gt, valid, np.ones(valid.shape, dtype=bool))
    assert result.inliers == result.full and result.inlier_fraction == 1.0
    assert result.full == flow_errors(pred, gt, valid)


def test_flow_masked_pixels_are_ignored(hydrangea):
    pred, gt, valid = hydrangea
    mask = _random_mask(valid.shape, 0.3)
    result = flow_with_inliers(pred, gt, valid, mask)
    corrupted = pred.copy()
    corrupted[~mask] = 1e4  # anything outside the mask: must not matter
    assert flow_with_inliers(corrupted, gt, valid, mask).inliers == result.inliers
    # The same as evaluating the list of selected pixels directly.
    sel = valid & mask
    err = np.linalg.norm(pred[sel].astype(np.float64) - gt[sel], axis=1)
    assert abs(result.inliers.epe - err.mean()) < 1e-9 and result.inliers.pixels == int(sel.sum())
    assert result.inlier_fraction == pytest.approx(sel.sum() / valid.sum())
    assert result.inlier_pixels == int(sel.sum()) and result.evaluated_pixels == int(valid.sum())


def test_flow_inliers_on_low_error_pixels_lower_the_error(hydrangea):
    """What the paper measures: a mask on the well-estimated pixels gives a much lower error."""
    pred, gt, valid = hydrangea
    err = np.linalg.norm(pred - gt, axis=2)
    good = err < np.percentile(err[valid], 30)
    result = flow_with_inliers(pred, gt, valid, good)
    assert result.inliers.epe < 0.5 * result.full.epe
    none = flow_with_inliers(pred, gt, valid, np.zeros_like(valid))
    assert none.inliers.epe is None and none.inlier_fraction == 0.0


def test_depth_and_disparity_inliers(motorcycle):
    pred_disp, gt_disp = motorcycle
    gt_depth = disparity_to_depth(np.nan_to_num(gt_disp), F, B, DOFFS)
    pred_depth = disparity_to_depth(pred_disp, F, B, DOFFS)
    ones = np.ones(gt_depth.shape, dtype=bool)
    for crop in (None, "garg"):
        full = depth_with_inliers(pred_depth, gt_depth, ones, crop=crop, max_depth=80.0)
        assert full.inliers == full.full and full.inlier_fraction == 1.0
        assert full.full == depth_errors(pred_depth, gt_depth, crop=crop, max_depth=80.0)
    mask = _random_mask(gt_depth.shape, 0.35)
    result = depth_with_inliers(pred_depth, gt_depth, mask, crop=None)
    corrupted = np.where(mask, pred_depth, 1e3)
    assert depth_with_inliers(corrupted, gt_depth, mask, crop=None).inliers == result.inliers
    evaluated = depth_selection(gt_depth, crop=None)
    assert result.inlier_fraction == pytest.approx((evaluated & mask).sum() / evaluated.sum())
    sel = evaluated & mask
    assert abs(result.inliers.abs_rel - np.mean(np.abs(pred_depth[sel] - gt_depth[sel]) / gt_depth[sel])) < 1e-9

    disp_full = disparity_with_inliers(pred_disp, gt_disp, None, ones)
    assert disp_full.inliers == disp_full.full == disparity_errors(pred_disp, gt_disp)
    disp = disparity_with_inliers(np.where(mask, pred_disp, -50.0), gt_disp, None, mask)
    assert disp.inliers == disparity_with_inliers(pred_disp, gt_disp, None, mask).inliers


def test_resize_mask_and_fraction():
    small = np.array([[1, 0], [0, 1]], dtype=bool)
    big = resize_mask(small, 4, 4)
    np.testing.assert_array_equal(big, np.kron(small, np.ones((2, 2), dtype=bool)))
    assert inlier_fraction(big, np.ones((4, 4), dtype=bool)) == 0.5
    assert inlier_fraction(big, np.zeros((4, 4), dtype=bool)) is None
    with pytest.raises(ValueError, match="HxW"):
        resize_mask(np.ones((2, 2, 2)), 4, 4)


def test_tally_pools_the_inlier_fraction(hydrangea):
    pred, gt, valid = hydrangea
    tally = FlowTally()
    masks = [_random_mask(valid.shape, 0.2, seed=1), _random_mask(valid.shape, 0.6, seed=2)]
    for i, mask in enumerate(masks):
        tally.add(f"img{i}", pred, None, gt, valid, mask=mask)
    out = tally.summary()
    want = sum((valid & m).sum() for m in masks) / (2 * valid.sum())
    assert out["inliers"]["all"]["inlier_fraction"] == pytest.approx(want)
    assert out["inliers"]["all"]["images"] == 2 and out["all"]["images"] == 2


def test_eval_inliers_command(motorcycle, hydrangea, tmp_path, shared_data, capsys):
    pred_disp, gt_disp = motorcycle
    mask = _random_mask(gt_disp.shape, 0.4)
    np.save(tmp_path / "pred.npy", pred_disp)
    write_mask(tmp_path / "mask.png", mask)
    gt_file = shared_data / "middlebury2014_motorcycle_quarter" / "motorcycle_disp.npz"
    assert main(["eval", "inliers", "--kind", "disparity", "--mask", str(tmp_path / "mask.png"),
                 "--pred", str(tmp_path / "pred.npy"), "--gt", str(gt_file), "--pred-kind", "disparity",
                 "--gt-kind", "disparity", "--focal", str(F), "--baseline", str(B), "--doffs", str(DOFFS)]) == 0
    out = json.loads(capsys.readouterr().out)
    want = disparity_with_inliers(pred_disp, gt_disp, None, mask)
    assert abs(out["disparity"]["inliers"]["epe"] - want.inliers.epe) < 1e-9
    assert abs(out["disparity"]["inliers"]["inlier_fraction"] - want.inlier_fraction) < 1e-12
    gt_depth = disparity_to_depth(np.nan_to_num(gt_disp), F, B, DOFFS)
    depth_want = depth_with_inliers(disparity_to_depth(pred_disp, F, B, DOFFS), gt_depth, mask, crop=None)
    got = out["depth"]["nocrop_cap80_inliers"]
    assert abs(got["rmse"] - depth_want.inliers.rmse) < 1e-9
    assert abs(got["inlier_fraction"] - depth_want.inlier_fraction) < 1e-12

    pred, gt, valid = hydrangea
    from egomotion.data.flo import write_flo

    write_flo(tmp_path / "flow.flo", pred)
    write_mask(tmp_path / "flow_mask.png", mask[:valid.shape[0], :valid.shape[1]])
    flo = shared_data / "middlebury_flow_other_gt" / "other-gt-flow" / "Hydrangea" / "flow10.flo"
    assert main(["eval", "inliers", "--kind", "flow", "--mask", str(tmp_path / "flow_mask.png"),
                 "--pred", str(tmp_path / "flow.flo"), "--gt", str(flo)]) == 0
    out = json.loads(capsys.readouterr().out)
    flow_want = flow_with_inliers(pred, gt, valid, mask[:valid.shape[0], :valid.shape[1]])
    assert abs(out["inliers"]["all"]["epe"] - flow_want.inliers.epe) < 1e-9
    assert abs(out["all"]["epe"] - flow_want.full.epe) < 1e-9
