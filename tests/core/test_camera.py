"""Camera: KITTI calibration parsing, baseline, rescaling."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.camera import CalibrationError, Camera, read_kitti_calib


def test_kitti_calib_gives_intrinsics_and_baseline(shared_data):
    calib = shared_data / "kitti_odom_00_stereo_f000-099/sequences/00/calib.txt"
    cam = Camera.from_kitti_calib(calib, 1241, 376)
    assert cam.fx == pytest.approx(718.856)
    assert cam.cx == pytest.approx(607.1928)
    assert cam.cy == pytest.approx(185.2157)
    assert cam.baseline == pytest.approx(386.1448 / 718.856, rel=1e-9)
    colour = Camera.from_kitti_calib(calib, 1241, 376, left="P2", right="P3")
    # P2[0,3] = 45.38225, P3[0,3] = -337.2877 -> colour baseline (45.38225 + 337.2877) / fx
    assert colour.baseline == pytest.approx((45.38225 + 337.2877) / 718.856, rel=1e-9)


def test_scaling_maps_pixel_centres_consistently():
    cam = Camera(fx=700.0, fy=700.0, cx=600.0, cy=180.0, baseline=0.54, width=1200, height=360)
    small = cam.scaled(448, 128)
    assert small.fx == pytest.approx(700 * 448 / 1200)
    assert small.fy == pytest.approx(700 * 128 / 360)
    # A 3-D point projects to the pixel that the resize maps its full-size pixel to.
    X = np.array([2.0, -1.0, 10.0])
    u_full = cam.fx * X[0] / X[2] + cam.cx
    u_small = small.fx * X[0] / X[2] + small.cx
    assert u_small == pytest.approx((u_full + 0.5) * 448 / 1200 - 0.5)
    assert small.baseline == cam.baseline
    assert cam.scaled(1200, 360) is cam


def test_depth_from_disparity_marks_invalid_as_zero():
    cam = Camera(fx=500.0, fy=500.0, cx=10.0, cy=10.0, baseline=0.5, width=20, height=20)
    depth = cam.depth_from_disparity(np.array([[10.0, 0.0, -1.0]]))
    np.testing.assert_allclose(depth, [[25.0, 0.0, 0.0]])


def test_bad_calibration_files_name_the_problem(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        Camera.from_kitti_calib(tmp_path / "nope.txt", 10, 10)
    bad = tmp_path / "calib.txt"
    bad.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(CalibrationError, match="no 'P1:' row"):
        Camera.from_kitti_calib(bad, 10, 10)
    bad.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 x\n")
    with pytest.raises(CalibrationError, match="non-numeric"):
        read_kitti_calib(bad)
    bad.write_text("P0: 700 0 5 0 0 700 5 0 0 0 1 0\nP1: 700 0 5 300 0 700 5 0 0 0 1 0\n")
    with pytest.raises(CalibrationError, match="not to the right"):
        Camera.from_kitti_calib(bad, 10, 10)
    with pytest.raises(CalibrationError, match="fx"):
        Camera(fx=float("nan"), fy=1.0, cx=0.0, cy=0.0, baseline=1.0, width=4, height=4)


def test_dict_round_trip():
    cam = Camera(fx=1.5, fy=2.5, cx=3.0, cy=4.0, baseline=0.5, width=64, height=32)
    assert Camera.from_dict(cam.to_dict()) == cam
