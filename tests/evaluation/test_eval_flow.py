"""Flow metrics on the real Middlebury scenes: our EPE / Fl of DIS flow equal a plain numpy computation,
known perturbations move EPE by the known amount, and ``egomotion eval flow`` prints the same numbers."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from egomotion.cli import main
from egomotion.data.flo import read_flo, write_flo
from egomotion.evaluation.flow import (
    FlowErrors,
    fill_invalid,
    flow_errors,
    outlier_map,
    resize_flow,
    summarize,
)

SCENES = ("Dimetrodon", "Grove2", "Grove3", "Hydrangea", "RubberWhale", "Urban2", "Urban3", "Venus")


@pytest.fixture(scope="module")
def middlebury(shared_data):
    """Per scene: (DIS flow frame10 -> frame11, GT flow, GT validity)."""
    root = shared_data / "middlebury_flow_other_gt"
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    out = {}
    for scene in SCENES:
        f0 = cv2.imread(str(root / "other-data" / scene / "frame10.png"), cv2.IMREAD_GRAYSCALE)
        f1 = cv2.imread(str(root / "other-data" / scene / "frame11.png"), cv2.IMREAD_GRAYSCALE)
        gt, valid = read_flo(root / "other-gt-flow" / scene / "flow10.flo")
        out[scene] = (dis.calc(f0, f1, None), gt, valid)
    return out


def plain_metrics(pred, gt, valid):
    """EPE and Fl the straightforward way, on the list of valid pixels."""
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    err = np.linalg.norm(p - g, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        outlier = (err > 3.0) & (err / np.linalg.norm(g, axis=1) > 0.05)
    return err.mean(), 100.0 * outlier.mean(), err.sum(), int(outlier.sum())


def test_epe_and_fl_of_dis_match_plain_numpy_on_all_eight_scenes(middlebury):
    for scene, (pred, gt, valid) in middlebury.items():
        ours = flow_errors(pred, gt, valid)
        epe, fl, _, outliers = plain_metrics(pred, gt, valid)
        assert ours.pixels == int(valid.sum())
        assert abs(ours.epe - epe) < 1e-6, scene
        assert abs(ours.fl_percent - fl) < 1e-6, scene
        assert ours.outliers == outliers
        # DIS must beat zero flow on every scene: the GT's (u, v) order and sign are read right.
        assert ours.epe < flow_errors(np.zeros_like(gt), gt, valid).epe, scene


def test_known_offsets_move_epe_by_their_length(middlebury):
    for scene, (_, gt, valid) in middlebury.items():
        moved = gt + np.array([3.0, 4.0], dtype=np.float32)
        result = flow_errors(moved, gt, valid)
        assert abs(result.epe - 5.0) < 1e-6, scene
        # 5 px > 3 px and > 5 % of |gt| (all GT magnitudes are < 30 px here): every pixel is an outlier.
        assert result.fl_percent == 100.0
        small = flow_errors(gt + np.array([0.3, -0.4], dtype=np.float32), gt, valid)
        assert abs(small.epe - 0.5) < 1e-6 and small.fl_percent == 0.0
        exact = flow_errors(gt, gt, valid)
        assert exact.epe == 0.0 and exact.fl_percent == 0.0


def test_offset_on_a_known_share_of_pixels(middlebury):
    _, gt, valid = middlebury["Grove2"]  # 100 % valid GT
    pred = gt.copy()
    pred[::2] += np.array([6.0, 8.0], dtype=np.float32)  # every other row: EPE 10
    rows_moved = valid[::2].sum() / valid.sum()
    result = flow_errors(pred, gt, valid)
    assert abs(result.epe - 10.0 * rows_moved) < 1e-6
    assert abs(result.fl_percent - 100.0 * rows_moved) < 1e-6


def test_fl_needs_both_thresholds():
    gt = np.zeros((16, 16, 2))
    gt[..., 0] = 100.0  # |gt| = 100: 5 % is 5 px
    pred = gt.copy()
    pred[0, :, 0] += 4.0  # > 3 px but < 5 %: not an outlier
    pred[1, :, 0] += 6.0  # > 3 px and > 5 %: outlier
    marks = outlier_map(pred, gt)
    assert not marks[0].any() and marks[1].all()
    small = np.zeros((16, 16, 2))
    assert not outlier_map(small + 2.0, small).any()  # 2.8 px < 3 px, although 100 % of |gt| = 0


def test_invalid_pixels_are_ignored_and_shape_errors_are_clear(middlebury):
    pred, gt, valid = middlebury["Hydrangea"]  # 93.4 % valid
    garbage = pred.copy()
    garbage[~valid] = 1e6
    assert flow_errors(garbage, gt, valid) == flow_errors(pred, gt, valid)
    with pytest.raises(ValueError, match="resize_flow"):
        flow_errors(pred[:-1], gt, valid)
    nan_pred = pred.copy()
    nan_pred[valid.nonzero()[0][0], valid.nonzero()[1][0]] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        flow_errors(nan_pred, gt, valid)


def test_dataset_summary_is_per_image_mean_epe_and_pooled_fl():
    a = FlowErrors(epe=1.0, fl_percent=10.0, pixels=100, epe_sum=100.0, outliers=10)
    b = FlowErrors(epe=4.0, fl_percent=50.0, pixels=300, epe_sum=1200.0, outliers=150)
    s = summarize([a, b, FlowErrors(None, None, 0, 0.0, 0)])
    assert s.images == 2 and s.pixels == 400
    assert s.epe == 2.5 and s.epe_pooled == 1300.0 / 400
    assert s.fl_percent == 100.0 * 160 / 400 and s.fl_mean_percent == 30.0


def test_resize_flow_scales_vectors_and_fill_uses_nearest_valid():
    flow = np.zeros((10, 20, 2), dtype=np.float32)
    flow[..., 0], flow[..., 1] = 2.0, 1.0
    big = resize_flow(flow, 60, 20)
    assert big.shape == (20, 60, 2)
    np.testing.assert_allclose(big[..., 0], 6.0)
    np.testing.assert_allclose(big[..., 1], 2.0)
    values = np.arange(20, dtype=np.float64).reshape(4, 5)
    valid = np.zeros((4, 5), dtype=bool)
    valid[0, 0] = valid[3, 4] = True
    filled = fill_invalid(values, valid)
    assert filled[0, 1] == values[0, 0] and filled[3, 3] == values[3, 4] and filled[3, 4] == values[3, 4]


def test_eval_flow_command_prints_the_same_numbers(middlebury, tmp_path, shared_data, capsys):
    pred_dir, gt_dir = tmp_path / "pred", tmp_path / "gt"
    pred_dir.mkdir()
    gt_dir.mkdir()
    root = shared_data / "middlebury_flow_other_gt" / "other-gt-flow"
    expected = []
    for scene, (pred, gt, valid) in middlebury.items():
        write_flo(pred_dir / f"{scene}.flo", pred)
        shutil.copy(root / scene / "flow10.flo", gt_dir / f"{scene}.flo")
        expected.append(flow_errors(pred, gt, valid))
    assert main(["eval", "flow", "--pred", str(pred_dir), "--gt", str(gt_dir), "--per-image"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["images"] == 8 and out["density"] == 1.0
    want = summarize(expected)
    for key in ("epe", "fl_percent", "epe_pooled", "fl_mean_percent"):
        assert abs(out["all"][key] - getattr(want, key)) < 1e-9, key
    for scene, e in zip(SCENES, expected):
        assert abs(out["per_image"][scene]["all"]["epe"] - e.epe) < 1e-9


def test_eval_flow_command_errors_name_the_problem(tmp_path, capsys):
    write_flo(tmp_path / "a.flo", np.zeros((16, 16, 2), dtype=np.float32))
    write_flo(tmp_path / "b.flo", np.zeros((20, 16, 2), dtype=np.float32))
    assert main(["eval", "flow", "--pred", str(tmp_path / "a.flo"), "--gt", str(tmp_path / "missing.flo")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["eval", "flow", "--pred", str(tmp_path / "a.flo"), "--gt", str(tmp_path / "b.flo")]) == 2
    assert "--resize" in capsys.readouterr().err
    assert main(["eval", "flow", "--pred", str(tmp_path / "a.flo"), "--gt", str(tmp_path / "b.flo"), "--resize"]) == 0


def test_classical_front_end_flow_scored_like_plain_numpy(shared_data):
    """The project's own DIS front end on Urban3 (a 17 px motion scene): EPE / Fl over its valid pixels."""
    classical = pytest.importorskip("egomotion.frontends.classical")
    from egomotion.camera import Camera
    from egomotion.images import read_image

    root = shared_data / "middlebury_flow_other_gt"
    f0 = read_image(root / "other-data" / "Urban3" / "frame10.png")
    f1 = read_image(root / "other-data" / "Urban3" / "frame11.png")
    gt, valid = read_flo(root / "other-gt-flow" / "Urban3" / "flow10.flo")
    camera = Camera(500.0, 500.0, 319.5, 239.5, 0.5, f0.shape[1], f0.shape[0])  # flow needs no calibration
    out = classical.ClassicalFrontend().predict(f0, f0, f1, camera)
    sel = valid & (out.flow_valid if out.flow_valid is not None else True)
    ours = flow_errors(out.flow, gt, sel)
    epe, fl, _, _ = plain_metrics(out.flow, gt, sel)
    assert abs(ours.epe - epe) < 1e-6 and abs(ours.fl_percent - fl) < 1e-6
    assert ours.epe < flow_errors(np.zeros_like(gt), gt, sel).epe
