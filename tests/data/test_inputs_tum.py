"""``poses.tum`` beside ``poses.txt``: TUM rows stamped with the input's own clock (KITTI's times.txt; its frame
numbers at 10 Hz without one), read back as the same poses; every reader is a StereoSequence."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egomotion.cli import main
from egomotion.data.inputs import open_input
from egomotion.data.sequence import StereoSequence
from egomotion.poses import PoseFileError, read_kitti_poses, read_tum_poses, write_tum_poses
from inputs_support import make_clip, write_bag, write_euroc, write_opencv_calibration, write_stereo_folder


def test_tum_rows_round_trip_with_w_last_and_positive(tmp_path):
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[1, :3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    poses[2, :3, :3] = Rotation.from_rotvec([0.0, np.pi * 0.999, 0.0]).as_matrix()
    poses[:, :3, 3] = [[0, 0, 0], [1.5, -2.0, 3.25], [4, 5, 6]]
    write_tum_poses(tmp_path / "p.tum", [1403636579.763555, 1403636579.813555, 1403636579.863555], poses)
    rows = [line.split() for line in (tmp_path / "p.tum").read_text().splitlines()]
    assert rows[0] == ["1403636579.763555", *["0.000000000"] * 6, "1.000000000"]
    assert all(float(row[7]) >= 0 for row in rows)
    times, back = read_tum_poses(tmp_path / "p.tum")
    np.testing.assert_allclose(times, [1403636579.763555, 1403636579.813555, 1403636579.863555], atol=1e-6)
    np.testing.assert_allclose(back, poses, atol=1e-8)
    with pytest.raises(ValueError, match="2 timestamps for 3 poses"):
        write_tum_poses(tmp_path / "q.tum", [0.0, 1.0], poses)
    (tmp_path / "bad.tum").write_text("0 1 2 3\n")
    with pytest.raises(PoseFileError, match="expected 8 numbers"):
        read_tum_poses(tmp_path / "bad.tum")


def test_a_kitti_run_writes_poses_tum_from_times_txt_or_at_10_hz(sample_root, tmp_path):
    clip = make_clip(sample_root, tmp_path / "kitti", 4)
    times_txt = clip.root / "sequences" / "00" / "times.txt"
    times_txt.write_text("".join(f"{12.5 + 0.103 * k:.6e}\n" for k in range(4)))
    out = tmp_path / "out"
    assert main(["run", "--data", str(clip.root), "--sequence", "00", "--out", str(out), "--quiet"]) == 0
    times, poses = read_tum_poses(out / "poses.tum")
    np.testing.assert_allclose(times, 12.5 + 0.103 * np.arange(4), atol=1e-6)
    np.testing.assert_allclose(poses, read_kitti_poses(out / "poses.txt"), atol=1e-8)
    times_txt.unlink()
    assert main(["run", "--data", str(clip.root), "--out", str(tmp_path / "o2"), "--quiet"]) == 0
    np.testing.assert_allclose(read_tum_poses(tmp_path / "o2" / "poses.tum")[0], [0.0, 0.1, 0.2, 0.3], atol=1e-9)


def test_every_reader_is_a_stereo_sequence_with_its_frames_windowed(sample_root, tmp_path):
    clip = make_clip(sample_root, tmp_path / "kitti", 4)
    folder = write_stereo_folder(clip, tmp_path / "cam")
    write_opencv_calibration(clip, folder / "calib.yaml")
    inputs = [clip.root, write_bag(clip, tmp_path / "bag", "mcap"), write_euroc(clip, tmp_path / "euroc"), folder]
    for path in inputs:
        sequence = open_input(path)
        assert isinstance(sequence, StereoSequence), path
        part = sequence.window(1, 4, 2)
        assert part.frame_indices == [1, 3] and len(part) == 2
        np.testing.assert_array_equal(part.frame(1).left, clip.lefts[3])
        assert part.frame(0, right=False).right is None
        assert sequence.truncated(2).frame_indices == [0, 1]
