"""KITTI pose files and accumulation."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.poses import PoseFileError, accumulate, read_kitti_poses, relative_poses, write_kitti_poses


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = q, rng.normal(size=3)
    return pose


def test_write_read_round_trip_and_accumulate(tmp_path):
    rng = np.random.default_rng(0)
    rel = [_random_pose(rng) for _ in range(5)]
    absolute = accumulate(rel)
    np.testing.assert_allclose(absolute[0], np.eye(4))
    np.testing.assert_allclose(relative_poses(absolute), np.stack(rel), atol=1e-12)
    write_kitti_poses(tmp_path / "p.txt", absolute)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "p.txt"), absolute, atol=1e-8)


def test_reads_indexed_rows(shared_data):
    poses = read_kitti_poses(shared_data / "kitti_odom_metric_reference/kitti_odom_eval_examples/example_0/09.txt")
    assert poses.shape == (1589, 4, 4)


def test_bad_pose_files(tmp_path):
    with pytest.raises(PoseFileError, match="not found"):
        read_kitti_poses(tmp_path / "none.txt")
    (tmp_path / "p.txt").write_text("1 2 3\n")
    with pytest.raises(PoseFileError, match="expected 12 numbers"):
        read_kitti_poses(tmp_path / "p.txt")
    (tmp_path / "p.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 nan\n")
    with pytest.raises(PoseFileError, match="NaN"):
        read_kitti_poses(tmp_path / "p.txt")
