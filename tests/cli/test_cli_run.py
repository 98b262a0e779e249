"""``egomotion run``: bad input exits non-zero with a message naming the problem; Estimator input checks."""
from __future__ import annotations

import csv
import logging
import shutil

import numpy as np
import pytest

from egomotion.cli import main
from egomotion.data.kitti import open_kitti_sequence
from egomotion.estimator import Estimator, EstimatorConfig
from egomotion.estimator_options import parse_size
from egomotion.frontends import make_frontend
from egomotion.images import ImageError
from egomotion.poses import read_kitti_poses


def _small_copy(sample_root, tmp_path, frames: int = 3):
    dst = tmp_path / "data" / "sequences" / "06"
    for cam in ("image_0", "image_1"):
        (dst / cam).mkdir(parents=True)
        for i in range(frames):
            shutil.copy(sample_root / "sequences/06" / cam / f"{i:06d}.png", dst / cam / f"{i:06d}.png")
    shutil.copy(sample_root / "sequences/06/calib.txt", dst / "calib.txt")
    return tmp_path / "data"


def test_missing_sequence_exits_2_naming_it(tmp_path, capsys):
    code = main(["run", "--data", str(tmp_path), "--sequence", "42", "--out", str(tmp_path / "o"), "--quiet"])
    assert code == 2
    assert "not a KITTI odometry root" in capsys.readouterr().err  # a wrong root said as such


def test_no_estimable_pair_exits_2_naming_the_corrupt_file(sample_root, tmp_path, capsys):
    """Two frames, the second corrupt: no pair is left to estimate, so the run fails naming the file."""
    data = _small_copy(sample_root, tmp_path, frames=2)
    (data / "sequences/06/image_1/000001.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    code = main(["run", "--data", str(data), "--sequence", "06", "--out", str(tmp_path / "o"), "--quiet"])
    assert code == 2
    assert "image_1/000001.png" in capsys.readouterr().err


def test_unreadable_frame_mid_sequence_is_reported_and_bridged(sample_root, tmp_path, capsys):
    """A truncated PNG in the middle: warning naming it, a no_estimate row with the reason, the pose held at
    that frame and the next frame estimated from the one before the gap (so the trajectory does not lose it)."""
    data = _small_copy(sample_root, tmp_path, frames=6)
    bad = data / "sequences/06/image_0/000003.png"
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    out = tmp_path / "o"
    code = main(["run", "--data", str(data), "--sequence", "06", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "warning: frame 3 skipped" in err and "unreadable image" in err and "image_0/000003.png" in err

    with open(out / "motion.csv", newline="") as handle:
        rows = {int(r["frame"]): r for r in csv.DictReader(handle)}
    assert sorted(rows) == [1, 2, 3, 4, 5]
    assert rows[3]["status"] == "no_estimate" and "image_0/000003.png" in rows[3]["reason"]
    assert all(rows[f]["status"] == "ok" for f in (1, 2, 4, 5))

    poses = np.loadtxt(out / "poses.txt").reshape(-1, 3, 4)
    assert poses.shape[0] == 6
    np.testing.assert_array_equal(poses[3], poses[2])  # held
    gt = read_kitti_poses(sample_root / "poses" / "06.txt")[:6]
    gt_positions = (np.linalg.inv(gt[0]) @ gt)[:, :3, 3]
    # The bridged pair (2 -> 4) carries both steps (~2.4 m): frames 4 and 5 land within a few cm of the ground
    # truth (measured 5 and 7 cm); holding the missing step as identity would leave them ~1.2 m short.
    for frame in (4, 5):
        assert np.linalg.norm(poses[frame][:, 3] - gt_positions[frame]) < 0.25, frame


def test_partial_ground_truth_runs_without_metrics_and_warns(sample_root, tmp_path, caplog):
    data = _small_copy(sample_root, tmp_path, frames=4)
    (data / "poses").mkdir()
    rows = (sample_root / "poses" / "06.txt").read_text().splitlines()[:2]
    (data / "poses" / "06.txt").write_text("\n".join(rows) + "\n")
    out = tmp_path / "o"
    with caplog.at_level(logging.WARNING, logger="egomotion.data.kitti"):
        assert main(["run", "--data", str(data), "--sequence", "06", "--out", str(out), "--quiet"]) == 0
    assert len((out / "poses.txt").read_text().splitlines()) == 4
    assert not (out / "metrics.json").exists()
    warning = " ".join(r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    assert "poses/06.txt: 2 poses cover 2 of the 4 frames 0..3" in warning and "without ground truth" in warning


def test_bad_size_option_exits_2(sample_root, tmp_path, capsys):
    data = _small_copy(sample_root, tmp_path)
    code = main(["run", "--data", str(data), "--sequence", "06", "--out", str(tmp_path / "o"), "--size", "big"])
    assert code == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().err


def test_run_without_ground_truth_writes_poses_but_no_metrics(sample_root, tmp_path):
    data = _small_copy(sample_root, tmp_path)
    out = tmp_path / "o"
    assert main(["run", "--data", str(data), "--sequence", "06", "--out", str(out), "--quiet"]) == 0
    assert len((out / "poses.txt").read_text().splitlines()) == 3
    assert (out / "motion.csv").is_file() and (out / "trajectory.png").is_file()
    assert not (out / "metrics.json").exists()


def test_estimator_rejects_images_that_do_not_match_the_camera(sample_root):
    seq = open_kitti_sequence(sample_root, "06")
    frame = seq.frame(0)
    estimator = Estimator(make_frontend("classical"), EstimatorConfig(size=parse_size("448x128")))
    with pytest.raises(ImageError, match="right_t: size 600x370 does not match"):
        estimator.step(frame.left, frame.right[:, :600], frame.left, seq.camera)
    bad = frame.left.astype(np.float32)
    bad[5, 5] = np.nan
    with pytest.raises(ImageError, match="left_t1: image has NaN"):
        estimator.step(frame.left, frame.right, bad, seq.camera)


def test_adapt_minutes_is_refused_without_the_learned_front_end_or_with_a_bad_duration(sample_root, tmp_path, capsys):
    """``--adapt-minutes`` adapts the learned model to the sequence before the run: with the classical front end,
    or with no time to adapt, it is a one-line error (exit 2) before anything is trained or written."""
    base = ["run", "--data", str(sample_root), "--sequence", "06", "--max-frames", "3", "--quiet"]
    assert main([*base, "--out", str(tmp_path / "a"), "--adapt-minutes", "1"]) == 2
    assert "--adapt-minutes adapts the learned front end's model: add --frontend learned" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "b"), "--frontend", "learned", "--adapt-minutes", "0"]) == 2
    assert "--adapt-minutes must be > 0, got 0" in capsys.readouterr().err
    assert not (tmp_path / "a" / "adapt").exists() and not (tmp_path / "b" / "adapt").exists()


@pytest.mark.slow  # the pseudo-labels, two photometric evaluations and a few seconds of training
def test_adapt_minutes_adapts_the_model_to_the_sequence_then_runs_it(sample_root, tmp_path):
    """``egomotion run --frontend learned --adapt-minutes M``: one command adapts the shipped model on the very
    frames it then runs (``OUT/adapt/model.ckpt``) and runs them with it (the run's model_id is the adapted one)."""
    import json
    import shutil

    from egomotion.models.checkpoint import read_header
    from egomotion.models.default_model import default_checkpoint

    src, root = sample_root / "sequences" / "06", tmp_path / "kitti"
    for cam in ("image_0", "image_1"):
        (root / "sequences" / "06" / cam).mkdir(parents=True)
        for i in range(4):
            shutil.copy(src / cam / f"{i:06d}.png", root / "sequences" / "06" / cam / f"{i:06d}.png")
    shutil.copy(src / "calib.txt", root / "sequences" / "06" / "calib.txt")
    (root / "poses").mkdir()
    poses = (sample_root / "poses" / "06.txt").read_text().splitlines()[:4]
    (root / "poses" / "06.txt").write_text("\n".join(poses) + "\n")
    out = tmp_path / "run"
    assert main(["run", "--data", str(root), "--sequence", "06", "--out", str(out), "--frontend", "learned",
                 "--adapt-minutes", "0.02", "--processes", "1", "--quiet"]) == 0
    adapted = json.loads((out / "adapt" / "adapt.json").read_text())
    assert (out / "adapt" / "model.ckpt").is_file() and adapted["steps"] >= 1
    assert adapted["initial_model_id"] == read_header(default_checkpoint())["model_id"] != adapted["model_id"]
    assert json.loads((out / "metrics.json").read_text())["model_id"] == adapted["model_id"]  # run with it
    assert len((out / "poses.txt").read_text().splitlines()) == 4
    assert [line.split(",")[1] for line in (out / "motion.csv").read_text().splitlines()[1:]] == ["ok"] * 3
