"""The textbook OpenCV stereo VO peer (GFTT + SGBM depth + KLT + PnP-RANSAC) on the bundled sample."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.baselines import OpenCVStereoVO, OpenCVVOConfig
from egomotion.camera import Camera
from egomotion.data.kitti import open_kitti_sequence
from egomotion.evaluation.odometry import evaluate_odometry
from egomotion.images import ImageError
from egomotion.poses import accumulate


@pytest.fixture(scope="module")
def sample(sample_root):
    return open_kitti_sequence(sample_root, "06").truncated(26)


def test_peer_gives_a_sane_trajectory(sample):
    vo = OpenCVStereoVO(OpenCVVOConfig(size=(448, 128)))
    frames = [sample.frame(i) for i in range(len(sample))]
    motions = [vo.step(a.left, a.right, b.left, sample.camera) for a, b in zip(frames, frames[1:])]
    assert all(m.ok for m in motions)
    assert {"disparity", "corners", "klt", "pnp"} <= set(motions[0].timings_ms)
    steps = np.array([m.pose[:3, 3] for m in motions])
    # ~1.2 m a frame forward (+z, KITTI camera axes), little sideways or vertical motion
    assert np.all((steps[:, 2] > 1.0) & (steps[:, 2] < 1.4))
    assert np.all(np.abs(steps[:, :2]) < 0.1)
    for m in motions:
        np.testing.assert_allclose(m.pose[:3, :3] @ m.pose[:3, :3].T, np.eye(3), atol=1e-9)
        assert m.inlier_mask.shape == (128, 448) and 20 < m.inlier_mask.sum() <= 2000
    gt = np.linalg.inv(sample.gt_poses[0]) @ sample.gt_poses
    metrics = evaluate_odometry(gt, accumulate([m.pose for m in motions]), lengths=(10, 20))
    assert metrics.t_rel_percent < 3.0  # measured 1.0 % over these 30 m (3 segments)


def test_peer_explains_when_it_has_no_estimate():
    camera = Camera(fx=300, fy=300, cx=112, cy=64, baseline=0.5, width=224, height=128)
    flat = np.full((128, 224), 120, dtype=np.uint8)
    motion = OpenCVStereoVO(OpenCVVOConfig(size=None)).step(flat, flat, flat, camera)
    assert not motion.ok and "corners" in motion.reason
    np.testing.assert_array_equal(motion.pose, np.eye(4))


def test_peer_rejects_bad_images():
    camera = Camera(fx=300, fy=300, cx=112, cy=64, baseline=0.5, width=224, height=128)
    good = np.zeros((128, 224), dtype=np.uint8)
    with pytest.raises(ImageError, match="does not match"):
        OpenCVStereoVO(OpenCVVOConfig(size=None)).step(good, good[:, :200], good, camera)


def test_peer_split_over_two_processes_gives_one_process_motions(sample):
    """The sequence layer drives the peer, which takes no guide, in processes as in one (a chunk's pairs are
    measured one by one there: a guide must not be passed to it)."""
    from egomotion.odometry import estimate_sequence

    vo = OpenCVStereoVO(OpenCVVOConfig(size=(448, 128)))
    short = sample.truncated(12)
    one = estimate_sequence(short, vo, processes=1)
    two = estimate_sequence(short, vo, processes=2)
    assert len(one) == len(two) == 11 and all(m.ok for m in two)
    np.testing.assert_allclose([m.pose for m in two], [m.pose for m in one], atol=1e-12)
