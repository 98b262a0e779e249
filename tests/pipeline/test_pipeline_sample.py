"""``egomotion run`` on the bundled KITTI 06 sample (frames 0-50) at 448x128, classical front end.

The t_rel bound comes from the odometry benchmark (docs/benchmarks.md: 1.10 % on these frames at 448x128 with
the defaults, 0.87 % with --no-motion-prior), with margin for other platforms' OpenCV builds.
"""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from egomotion.cli import main

T_REL_BOUND_PERCENT = 1.6
R_REL_BOUND_DEG_PER_100M = 3.5


def test_run_on_the_bundled_sample(sample_root, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", "--data", str(sample_root), "--sequence", "06", "--out", str(out),
                 "--size", "448x128", "--frontend", "classical", "--quiet", "--json"])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)  # --json: the metrics line alone

    frames = len(list((sample_root / "sequences" / "06" / "image_0").glob("*.png")))
    assert frames == 51
    poses = np.loadtxt(out / "poses.txt")
    assert poses.shape == (frames, 12)
    np.testing.assert_allclose(poses[0], [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0], atol=1e-12)
    # KITTI 06 drives ~1.2 m a frame straight ahead (+z): 59.9 m in all
    assert 55.0 < poses[-1, 11] < 65.0

    with open(out / "motion.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == frames - 1
    assert all(r["status"] == "ok" for r in rows)
    assert {"ms_disparity", "ms_flow", "ms_ransac", "ms_exact"} <= set(rows[0])
    assert min(float(r["inlier_ratio"]) for r in rows) > 0.3

    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == frames and metrics["no_estimate_frames"] == 0
    assert metrics["t_rel_percent"] == printed["t_rel_percent"]
    assert metrics["t_rel_percent"] < T_REL_BOUND_PERCENT
    assert metrics["r_rel_deg_per_100m"] < R_REL_BOUND_DEG_PER_100M
    assert abs(metrics["path_length_ratio"] - 1.0) < 0.02  # metric scale from the stereo baseline (1.006 measured)

    png = (out / "trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert list(out.glob("inliers_*.png"))


def test_overlapped_stages_give_the_motions_of_step_by_step(sample_root):
    """estimate_sequence runs the front end of the next pair while the geometry solves this one; the
    motions must be exactly those of calling Estimator.step pair by pair, in order."""
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.estimator_options import EstimatorOptions
    from egomotion.odometry import SequenceOdometry, estimate_sequence

    sequence = open_kitti_sequence(sample_root, "06").truncated(11)
    seen: list[int] = []
    overlapped = estimate_sequence(sequence, EstimatorOptions().build(), processes=1,
                                   progress=lambda done, total, motion: seen.append(done))
    estimator = EstimatorOptions().build()
    frames = [sequence.frame(i) for i in range(len(sequence))]
    stepped, odometry = [], SequenceOdometry(estimator)
    for a, b in zip(frames, frames[1:]):  # each pair guided by the one before, the chain restarting at frame 8
        stepped.append(estimator.step(a.left, a.right, b.left, sequence.camera, guide=odometry.guide(a.index, b.index)))
        odometry.record(a.index, b.index, stepped[-1])
    assert seen == list(range(1, len(sequence)))
    assert len(overlapped) == len(stepped) == 10
    for a, b in zip(overlapped, stepped):
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)
    assert {"preprocess", "flow", "flow_prior", "ransac", "exact", "total"} <= set(overlapped[1].timings_ms)
    # the disparity of each frame was prepared on the front-end thread while the pair before it was solved
    assert all("prepared_ahead" in m.timings_ms and "disparity" not in m.timings_ms for m in overlapped)


def test_overlapped_stages_raise_a_bad_frame_in_sequence_order(sample_root, tmp_path):
    """A frame that cannot be read stops the run with the error naming it, after the pairs before it."""
    import shutil

    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.estimator_options import EstimatorOptions
    from egomotion.images import ImageError
    from egomotion.odometry import estimate_sequence

    seq_dir = tmp_path / "sequences" / "06"
    for cam in ("image_0", "image_1"):
        (seq_dir / cam).mkdir(parents=True)
        for i in range(6):
            shutil.copy(sample_root / "sequences/06" / cam / f"{i:06d}.png", seq_dir / cam / f"{i:06d}.png")
    shutil.copy(sample_root / "sequences/06/calib.txt", seq_dir / "calib.txt")
    (seq_dir / "image_1" / "000004.png").write_bytes(b"not a png")
    done: list[int] = []
    with pytest.raises(ImageError, match="000004.png"):
        estimate_sequence(open_kitti_sequence(tmp_path, "06"), EstimatorOptions().build(),
                          progress=lambda n, total, motion: done.append(n))
    assert done == [1, 2, 3]  # pairs (0,1), (1,2), (2,3) were solved; (3,4) needs the bad frame


def test_motions_say_which_pixels_were_judged_and_overlays_tint_only_those(sample_root, tmp_path):
    """The border and the pixels without valid flow or disparity were never judged: the overlay leaves them as
    they are (they used to be drawn red, as if RANSAC had rejected them), and tints the rest green or red."""
    import cv2

    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.estimator_options import EstimatorOptions
    from egomotion.evaluation.plots import inlier_overlay
    from egomotion.pipeline import run_sequence

    sequence = open_kitti_sequence(sample_root, "06").truncated(4)
    result = run_sequence(sequence, EstimatorOptions().build(), tmp_path / "run", overlays=1, plots=True)
    motion = result.motions[0]
    valid, inliers = motion.valid_mask, motion.inlier_mask
    assert valid.dtype == bool and valid.shape == inliers.shape == motion.depth.shape == (128, 448)
    assert not (inliers & ~valid).any()  # every inlier was judged
    assert motion.inlier_ratio == pytest.approx(inliers.sum() / valid.sum())
    assert not valid[:, :8].any() and not valid[:8, :].any()  # the border is never judged...
    assert ((motion.depth > 0) & ~valid).mean() > 0.2  # ...nor many pixels that have a depth
    assert (valid & ~inliers).any()  # and some judged pixels are rejected

    left = sequence.frame(0).left
    drawn = cv2.cvtColor(cv2.imread(str(tmp_path / "run" / "inliers_000000.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(drawn, inlier_overlay(left, inliers, valid))
    np.testing.assert_array_equal(drawn[:20, :20], np.repeat(left[:20, :20, None], 3, axis=2))  # untinted
