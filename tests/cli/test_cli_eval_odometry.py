"""``egomotion eval odometry``: JSON on stdout, published values, clear errors that name the file."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from egomotion.cli import main
from egomotion.poses import read_kitti_poses, write_kitti_poses

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture()
def pose_files(tmp_path, sample_root):
    gt_path = sample_root / "poses/06.txt"
    gt = read_kitti_poses(gt_path)
    est = gt.copy()
    est[:, :3, 3] *= 1.02  # 2 % too long
    est_path = tmp_path / "est.txt"
    write_kitti_poses(est_path, est)
    return gt_path, est_path


def test_prints_metrics_json(pose_files, capsys):
    gt_path, est_path = pose_files
    assert main(["eval", "odometry", "--gt", str(gt_path), "--est", str(est_path), "--lengths", "10,20"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["lengths"] == [10.0, 20.0] and out["step"] == 10 and out["align"] == "none"
    # 2 % of each segment's chord, which overshoots the nominal length by under one frame (~1 m)
    assert 2.0 <= out["t_rel_percent"] <= 2.0 * (1 + 1.2 / 10)
    assert out["num_segments"] > 0 and out["est"] == str(est_path)
    assert out["path_length_ratio"] == pytest.approx(1.02, rel=1e-9)
    for key in ("r_rel_deg_per_100m", "per_length", "ate_rmse_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg",
                "end_point_drift_m", "end_point_drift_percent", "path_length_m"):
        assert key in out


def test_sim3_alignment_flag_removes_scale_error(pose_files, capsys):
    gt_path, est_path = pose_files
    assert main(["eval", "odometry", "--gt", str(gt_path), "--est", str(est_path), "--align", "sim3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["align"] == "sim3" and out["align_scale"] == pytest.approx(1 / 1.02, rel=1e-6)
    assert out["t_rel_percent"] == pytest.approx(0.0, abs=1e-4)


def test_indexed_estimate_reproduces_kitti_odom_eval(shared_data, capsys):
    ref = shared_data / "kitti_odom_metric_reference"
    argv = ["eval", "odometry", "--gt", str(ref / "gt_poses/10.txt"),
            "--est", str(ref / "kitti_odom_eval_examples/example_0/10.txt"), "--lengths", "kitti", "--align", "sim3"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["t_rel_percent"] == pytest.approx(3.297839536933298, rel=1e-3)
    assert out["r_rel_deg_per_100m"] == pytest.approx(0.3045899519453301, rel=1e-3)
    assert out["num_poses"] == 1197


def test_too_short_for_the_lengths_reports_null_with_reason(pose_files, capsys):
    gt_path, est_path = pose_files
    assert main(["eval", "odometry", "--gt", str(gt_path), "--est", str(est_path), "--lengths", "500"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["t_rel_percent"] is None and "no segment fits" in out["reason"]


def test_bad_files_exit_2_naming_the_file(tmp_path, pose_files, capsys):
    gt_path, est_path = pose_files
    corrupt = tmp_path / "corrupt.txt"
    corrupt.write_text("1 0 0 0 0 1 0 0 0 0 1 zero\n")
    short = tmp_path / "short.txt"
    write_kitti_poses(short, read_kitti_poses(est_path)[:10])
    nan = tmp_path / "nan.txt"
    nan.write_text(est_path.read_text().replace(est_path.read_text().split()[3], "nan", 1))
    for est in (corrupt, short, nan, tmp_path / "missing.txt"):
        assert main(["eval", "odometry", "--gt", str(gt_path), "--est", str(est)]) == 2
        err = capsys.readouterr().err
        assert str(est) in err and "error" in err
    assert main(["eval", "odometry", "--gt", str(gt_path), "--est", str(est_path), "--lengths", "10,x"]) == 2
    assert "--lengths" in capsys.readouterr().err


def test_indexed_estimate_outside_the_ground_truth_is_refused(tmp_path, pose_files, capsys):
    gt_path, est_path = pose_files
    rows = est_path.read_text().splitlines()
    indexed = tmp_path / "indexed.txt"
    indexed.write_text("".join(f"{i + 40} {row}\n" for i, row in enumerate(rows[:20])))  # frames 40..59 of 51
    assert main(["eval", "odometry", "--gt", str(gt_path), "--est", str(indexed)]) == 2
    assert "frame index 51" in capsys.readouterr().err


def test_console_entry_point_runs(pose_files):
    gt_path, est_path = pose_files
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-m", "egomotion", "eval", "odometry", "--gt", str(gt_path),
                           "--est", str(est_path)], capture_output=True, text=True, timeout=120, cwd=REPO, env=env)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["num_poses"] == len(np.loadtxt(gt_path))


def test_default_lengths_follow_the_path(tmp_path, capsys):
    """`auto`: the devkit's 100-800 m on a whole-sequence path, 10-50 m on an extract (as `egomotion run`)."""
    gt = np.tile(np.eye(4), (301, 1, 1))
    gt[:, 2, 3] = np.arange(301) * 1.0  # 300 m straight ahead
    est = gt.copy()
    est[:, 2, 3] *= 1.01
    write_kitti_poses(tmp_path / "gt.txt", gt)
    write_kitti_poses(tmp_path / "est.txt", est)
    assert main(["eval", "odometry", "--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["lengths"] == [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0]
    assert out["t_rel_percent"] == pytest.approx(1.0, rel=0.02)  # 100 and 200 m segments fit

