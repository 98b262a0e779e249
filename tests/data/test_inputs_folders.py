"""EuRoC folders and calibrated stereo folders in: copies of one clip give the poses of its KITTI-layout run, with
each calibration format (OpenCV FileStorage YAML/XML, a camera_info pair, Kalibr camchain, KITTI calib.txt); raw
copies rectify to aligned rows (OpenCV's stereoRectify, cv2.fisheye for Kalibr's pinhole-equi)."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import yaml

from egomotion.data.inputs import open_input
from egomotion.data.row_check import check_rows
from egomotion.poses import read_kitti_poses, read_tum_poses
from inputs_support import (CLIP_FRAMES, STAMP0_NS, distort, raw_models, run, write_euroc,
                            write_opencv_calibration, write_stereo_folder)

FRAMES = CLIP_FRAMES


@pytest.fixture(scope="module")
def kitti_run(clip_run):
    return clip_run[1]


def test_a_euroc_copy_gives_the_same_poses_and_metrics(clip, kitti_run, tmp_path):
    euroc = write_euroc(clip, tmp_path / "euroc")
    out = tmp_path / "out"
    assert run(euroc, out) == 0
    np.testing.assert_allclose(read_kitti_poses(out / "poses.txt"), read_kitti_poses(kitti_run / "poses.txt"),
                               atol=1e-6)
    # the ground truth, interpolated from the body's poses at twice the frame rate, gives the metrics of KITTI's
    ours, theirs = (json.loads((d / "metrics.json").read_text()) for d in (out, kitti_run))
    assert ours["ate_rmse_m"] == pytest.approx(theirs["ate_rmse_m"], abs=1e-4)
    times, _ = read_tum_poses(out / "poses.tum")  # EuRoC's ns stamps in seconds
    np.testing.assert_allclose(times, (STAMP0_NS + 1e8 * np.arange(FRAMES)) / 1e9, atol=1e-6)


def _camera_info_yaml(path, K, D, R, P, size, model="plumb_bob"):
    def block(rows, cols, values):
        return {"rows": rows, "cols": cols, "data": [float(v) for v in np.asarray(values).reshape(-1)]}

    path.write_text(yaml.safe_dump({
        "image_width": size[0], "image_height": size[1], "camera_name": path.stem, "distortion_model": model,
        "camera_matrix": block(3, 3, K), "distortion_coefficients": block(1, len(D), D),
        "rectification_matrix": block(3, 3, R), "projection_matrix": block(3, 4, P)}))
    return path


def _kalibr_yaml(path, clip, raw=None, model="radtan"):
    cam = clip.camera
    size = [clip.lefts[0].shape[1], clip.lefts[0].shape[0]]
    K = [clip.P(False)[:, :3]] * 2 if raw is None else [raw[0].K, raw[1].K]
    D = [[0.0] * 4] * 2 if raw is None else [raw[0].D[:4].tolist(), raw[1].D[:4].tolist()]
    R = [np.eye(3)] * 2 if raw is None else [raw[0].R, raw[1].R]
    T = np.eye(4)
    T[:3, :3] = R[1].T @ R[0]
    T[:3, 3] = R[1].T @ np.array([-cam.baseline, 0, 0])

    def camera(k):
        return {"camera_model": "pinhole", "intrinsics": [float(K[k][0, 0]), float(K[k][1, 1]), float(K[k][0, 2]),
                                                          float(K[k][1, 2])],
                "distortion_model": model, "distortion_coeffs": [float(v) for v in D[k]], "resolution": size,
                "rostopic": f"/cam{k}/image_raw"}

    path.write_text(yaml.safe_dump({"cam0": camera(0), "cam1": {**camera(1), "T_cn_cnm1": T.tolist()}}))
    return path


@pytest.mark.parametrize("calibration", ["opencv-yaml", "opencv-xml-R-T", "camera-info-pair", "kalibr", "kitti"])
def test_a_stereo_folder_with_each_calibration_gives_the_same_poses(clip, kitti_run, tmp_path, calibration):
    folder = write_stereo_folder(clip, tmp_path / "cam", names="frames" if calibration != "kalibr" else "stamps")
    size = (clip.lefts[0].shape[1], clip.lefts[0].shape[0])
    flags = []
    if calibration == "opencv-yaml":
        write_opencv_calibration(clip, folder / "calib.yaml")  # found in the folder: no --calib
    elif calibration == "opencv-xml-R-T":
        flags = ["--calib", str(write_opencv_calibration(clip, tmp_path / "stereo.xml", with_rectification=False))]
    elif calibration == "camera-info-pair":
        K = clip.P(False)[:, :3]
        left = _camera_info_yaml(tmp_path / "left.yaml", K, np.zeros(5), np.eye(3), clip.P(False), size)
        right = _camera_info_yaml(tmp_path / "right.yaml", K, np.zeros(5), np.eye(3), clip.P(True), size)
        flags = ["--calib", str(left), "--calib", str(right)]
    elif calibration == "kalibr":
        flags = ["--calib", str(_kalibr_yaml(tmp_path / "camchain.yaml", clip))]
    else:
        shutil.copy(clip.root / "sequences" / "00" / "calib.txt", folder / "calib.txt")
    out = tmp_path / "out"
    assert run(folder, out, *flags) == 0
    np.testing.assert_allclose(read_kitti_poses(out / "poses.txt"), read_kitti_poses(kitti_run / "poses.txt"),
                               atol=1e-6)


def _raw_folder(clip, path, raw):
    for side, images in (("left", clip.lefts), ("right", clip.rights)):
        (path / side).mkdir(parents=True)
        for k, pixels in enumerate(images[:3]):
            right = side == "right"
            cv2.imwrite(str(path / side / f"{k:04d}.png"), distort(pixels, raw[right], clip.P(right)))
    return path


@pytest.mark.parametrize("calibration", ["opencv", "kalibr-equi"])
def test_a_raw_stereo_folder_is_rectified_to_aligned_rows(clip, tmp_path, calibration):
    model = "equidistant" if calibration == "kalibr-equi" else "plumb_bob"
    raw = raw_models(clip, model)
    folder = _raw_folder(clip, tmp_path / "raw", raw)
    if calibration == "opencv":  # K D R T only: OpenCV's stereoRectify makes R1 R2 P1 P2
        calib = write_opencv_calibration(clip, folder / "calib.yaml", raw=raw, with_rectification=False)
    else:
        calib = _kalibr_yaml(folder / "camchain.yaml", clip, raw, model="equidistant")
    sequence = open_input(folder, calib=[calib])
    assert sequence.meta["rectification"] == "stereoRectify of the given R, T"
    assert sequence.camera.baseline == pytest.approx(clip.camera.baseline, rel=1e-6)
    check = check_rows(sequence)
    assert check.aligned and check.offset_px < 0.5, check
    unrectified = open_input(write_stereo_folder(clip, tmp_path / "plain"), calib=[calib])  # rectified frames
    assert not check_rows(unrectified).aligned  # remapped a second time: the rows no longer line up
