"""Raw stereo in: the clip made raw (a known distortion and a small rotation per camera, CameraInfo K/D/R/P as
image_proc reads them; radial-tangential and equidistant) and written as an MCAP bag gives a t_rel within 15 % of
the rectified run's; a wrong calibration is warned about with the rows' offset."""
from __future__ import annotations

import json

import numpy as np
import pytest

from egomotion.cli import main
from egomotion.data.bags import open_bag
from egomotion.data.rectify import Rectification
from egomotion.data.row_check import check_rows
from egomotion.evaluation.odometry import evaluate_odometry, resolve_lengths
from egomotion.poses import read_kitti_poses
from inputs_support import distort, make_clip, raw_models, write_bag

FRAMES = 51  # the whole sample: t_rel needs segments of 10 m or more


@pytest.fixture(scope="module")
def clip(sample_root, tmp_path_factory):
    return make_clip(sample_root, tmp_path_factory.mktemp("clip") / "kitti", FRAMES)


def _t_rel(clip, out) -> float:
    gt = np.linalg.inv(clip.sequence.gt_poses[0]) @ clip.sequence.gt_poses
    return evaluate_odometry(gt, read_kitti_poses(out / "poses.txt"), lengths=resolve_lengths("auto", gt)).t_rel_percent


@pytest.fixture(scope="module")
def rectified_t_rel(clip, tmp_path_factory):
    out = tmp_path_factory.mktemp("rectified")
    assert main(["run", "--data", str(clip.root), "--size", "448x128", "--out", str(out), "--quiet"]) == 0
    t_rel = _t_rel(clip, out)
    assert json.loads((out / "metrics.json").read_text())["t_rel_percent"] == pytest.approx(t_rel)
    return t_rel


@pytest.mark.slow  # three runs of 50 pairs: about 20 s each on a shared 2-core CPU
@pytest.mark.parametrize("model", ["plumb_bob", "equidistant"])
def test_a_raw_bag_is_rectified_to_the_rectified_runs_accuracy(clip, rectified_t_rel, tmp_path, capsys, model):
    raw = raw_models(clip, model)
    bag = write_bag(clip, tmp_path / "raw", "mcap", raw=raw)
    sequence = open_bag(bag)
    assert sequence.meta["rectification"] == "remapped with the given K, D, R, P"
    # the rectified frame is the clip's frame again (up to the two interpolations), the raw one is not
    inner = (slice(8, -8), slice(8, -8))
    rectified = np.abs(sequence.frame(5).left.astype(float) - clip.lefts[5])[inner].mean()
    unrectified = np.abs(distort(clip.lefts[5], raw[0], clip.P(False)).astype(float) - clip.lefts[5])[inner].mean()
    assert rectified < 6 and unrectified > 3 * rectified
    out = tmp_path / "out"
    assert main(["run", "--data", str(bag), "--size", "448x128", "--out", str(out), "--quiet"]) == 0
    assert "rows do not line up" not in capsys.readouterr().err
    t_rel = _t_rel(clip, out)
    assert abs(t_rel - rectified_t_rel) <= 0.15 * rectified_t_rel, (t_rel, rectified_t_rel)


def test_rows_that_do_not_line_up_are_warned_about_with_the_offset(sample_root, tmp_path, capsys):
    clip = make_clip(sample_root, tmp_path / "kitti", 6)
    raw = raw_models(clip)
    bag = write_bag(clip, tmp_path / "raw", "mcap", raw=raw)
    sequence = open_bag(bag)
    check = check_rows(sequence)
    assert check.aligned and check.offset_px < 0.5 and check.matches > 100
    sequence.rectification = Rectification(sequence.camera)  # as if the CameraInfo claimed rectified images
    check = check_rows(sequence)
    assert not check.aligned and "median vertical offset" in check.warning()
    # a calibration whose rotation is off by a degree: the run goes on, and says how far off the rows are
    wrong = (raw[0], type(raw[1])(raw[1].K, raw[1].D, raw[1].R @ _rotation_x(np.radians(1.0)), raw[1].model))
    bag = write_bag(clip, tmp_path / "wrong", "sqlite3", raw=raw, info_raw=wrong)
    assert main(["run", "--data", str(bag), "--size", "448x128", "--out", str(tmp_path / "o"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning: rectified rows do not line up: median vertical offset" in err


def _rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_a_right_projection_with_its_own_intrinsics_is_remapped_onto_the_lefts(sample_root, tmp_path):
    """A CameraInfo pair whose P's differ (no CALIB_ZERO_DISPARITY): the right image goes onto the left's camera."""
    from egomotion.data.calibration import CameraModel, StereoCalibration
    from egomotion.data.rectify import rectification

    clip = make_clip(sample_root, tmp_path / "kitti", 3)
    raw = raw_models(clip)
    P1, P2 = clip.P(False), clip.P(True)
    P2_own = P2.copy()
    P2_own[0, 2] += 6.0  # the right rectified camera's own principal point
    P2_own[0, 0] *= 1.01
    P2_own[0, 3] *= 1.01  # the same baseline
    calib = StereoCalibration(CameraModel(raw[0].K, raw[0].D, "radtan", None, raw[0].R, P1),
                              CameraModel(raw[1].K, raw[1].D, "radtan", None, raw[1].R, P2_own))
    rect = rectification(calib, clip.camera.size)
    assert rect.camera == clip.camera and "onto the left's rectified intrinsics" in rect.how
    # the raw image is the same whichever rectified intrinsics the calibration picked: made here with the clip's
    right = rect.apply(distort(clip.rights[1], raw[1], P2), right=True).astype(float)
    assert np.abs(right - clip.rights[1])[8:-8, 12:-12].mean() < 6
