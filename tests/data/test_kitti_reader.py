"""KITTI odometry layout reader: real extracts, odd start indices, clear errors."""
from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from egomotion.camera import CalibrationError
from egomotion.data.kitti import DatasetError, open_kitti_sequence
from egomotion.images import ImageError


def test_reads_bundled_sample(sample_root):
    seq = open_kitti_sequence(sample_root, "06")
    assert len(seq) == 51
    assert seq.camera.size == (1226, 370)
    assert seq.camera.baseline == pytest.approx(379.8145 / 707.0912, rel=1e-9)
    assert seq.gt_poses.shape == (51, 4, 4)
    np.testing.assert_allclose(seq.gt_poses[0], np.eye(4), atol=1e-6)
    frame = seq.frame(3)
    assert frame.index == 3 and frame.left.shape == (370, 1226) and frame.left.dtype == np.uint8
    assert seq.timestamps is None  # 06 extract has no times.txt


def test_reads_times_and_truncates(shared_data):
    seq = open_kitti_sequence(shared_data / "kitti_odom_00_stereo_f000-099", "00")
    assert len(seq) == 100 and seq.timestamps[1] == pytest.approx(0.1037359)
    short = seq.truncated(5)
    assert len(short) == 5 and short.gt_poses.shape == (5, 4, 4) and len(short.timestamps) == 5
    with pytest.raises(DatasetError, match="at least 2"):
        seq.truncated(1)


def _copy_frames(src_root: Path, dst_root: Path, frames: range, rename_offset: int = 0) -> None:
    src = src_root / "sequences" / "06"
    dst = dst_root / "sequences" / "06"
    for cam in ("image_0", "image_1"):
        (dst / cam).mkdir(parents=True)
        for i in frames:
            shutil.copy(src / cam / f"{i:06d}.png", dst / cam / f"{i + rename_offset:06d}.png")
    shutil.copy(src / "calib.txt", dst / "calib.txt")


def test_frames_may_start_at_any_index(sample_root, tmp_path):
    _copy_frames(sample_root, tmp_path, range(10, 14))
    (tmp_path / "poses").mkdir()
    shutil.copy(sample_root / "poses" / "06.txt", tmp_path / "poses" / "06.txt")
    seq = open_kitti_sequence(tmp_path, "06")
    assert seq.frame_indices == [10, 11, 12, 13]
    full = open_kitti_sequence(sample_root, "06")
    np.testing.assert_array_equal(seq.gt_poses, full.gt_poses[10:14])


def test_errors_name_the_problem(sample_root, tmp_path):
    with pytest.raises(DatasetError, match="not a KITTI odometry root"):
        open_kitti_sequence(tmp_path, "06")
    _copy_frames(sample_root, tmp_path, range(0, 3))
    (tmp_path / "sequences/06/calib.txt").unlink()
    with pytest.raises(CalibrationError, match="calibration file not found"):
        open_kitti_sequence(tmp_path, "06")
    shutil.copy(sample_root / "sequences/06/calib.txt", tmp_path / "sequences/06/calib.txt")
    (tmp_path / "sequences/06/image_1/000002.png").unlink()
    with pytest.raises(DatasetError, match="do not pair up"):
        open_kitti_sequence(tmp_path, "06")
    shutil.copy(sample_root / "sequences/06/image_1/000002.png", tmp_path / "sequences/06/image_1/000002.png")
    (tmp_path / "sequences/06/image_0/000001.png").write_bytes(b"\x89PNG not really")
    seq = open_kitti_sequence(tmp_path, "06")
    with pytest.raises(ImageError, match="000001.png"):
        seq.frame(1)
    assert 1 in seq.unreadable and "000001.png" in seq.unreadable[1]  # recorded for whoever skips it
    assert seq.unreadable[1] in seq.skipped_pair_reason(1)


def test_partial_ground_truth_is_ignored_with_a_warning(sample_root, tmp_path, caplog):
    _copy_frames(sample_root, tmp_path, range(0, 3))
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses/06.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with caplog.at_level(logging.WARNING, logger="egomotion.data.kitti"):
        seq = open_kitti_sequence(tmp_path, "06")
    assert len(seq) == 3 and seq.gt_poses is None
    assert "1 poses cover 1 of the 3 frames 0..2: running without ground truth" in caplog.text


def test_a_corrupt_first_frame_does_not_stop_opening(sample_root, tmp_path):
    _copy_frames(sample_root, tmp_path, range(0, 3))
    (tmp_path / "sequences/06/image_0/000000.png").write_bytes(b"\x89PNG truncated")
    seq = open_kitti_sequence(tmp_path, "06")
    assert seq.camera.size == (1226, 370)  # from the first readable frame
    with pytest.raises(ImageError, match="000000.png"):
        seq.frame(0)
    assert list(seq.unreadable) == [0] and seq.frame(1).left.shape == (370, 1226)
    assert "no readable frame before it" in seq.skipped_pair_reason(1) and "000000.png" in seq.skipped_pair_reason(1)
    for i in (1, 2):
        (tmp_path / f"sequences/06/image_0/00000{i}.png").write_bytes(b"")
    with pytest.raises(ImageError, match="000000.png, and no other left image"):
        open_kitti_sequence(tmp_path, "06")


def test_a_window_every_k_frames_keeps_indices_and_ground_truth(sample_root):
    """``window(start, stop, step)``: pairs ``step`` frames apart (the benchmarks' faster drive)."""
    sequence = open_kitti_sequence(sample_root, "06")
    every = sequence.window(0, 9, 4)
    assert every.frame_indices == [0, 4, 8] and len(every) == 3
    np.testing.assert_array_equal(every.gt_poses, sequence.gt_poses[[0, 4, 8]])
    assert every.left_paths[1] == sequence.left_paths[4]
    with pytest.raises(DatasetError, match="every 0 frames"):
        sequence.window(0, 9, 0)
    with pytest.raises(DatasetError, match="fewer than 2 frames"):
        sequence.window(0, 3, 5)
