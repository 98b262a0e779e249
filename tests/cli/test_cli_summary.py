"""What ``egomotion run`` and ``egomotion demo`` print: one readable summary from one formatter
(``egomotion.cli.summary``), the metrics as a JSON line with ``--json``, and a missing t_rel explained."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from egomotion.cli import main
from egomotion.cli.summary import JSON_METRICS, metrics_lines, skipped_frame_warnings

FAST = ["--size", "224x64", "--hypotheses", "30", "--processes", "1"]


def _run(capsys, sample: Path, out: Path, *flags: str, frames: int = 4) -> tuple[str, str]:
    assert main(["run", "--data", str(sample), "--sequence", "06", "--max-frames", str(frames), "--out", str(out),
                 "--quiet", *FAST, *flags]) == 0
    captured = capsys.readouterr()
    return captured.out, captured.err


def test_run_prints_a_readable_summary_and_explains_a_missing_t_rel(capsys, sample_root, tmp_path):
    out, err = _run(capsys, sample_root, tmp_path / "run")
    lines = out.splitlines()
    assert lines[0] == f"sequence 06 of {sample_root}, 4 frames, classical front end"
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["t_rel_percent"] is None  # 3.6 m driven: no 10 m segment fits
    assert lines[1:3] == [f"  {line}" for line in metrics_lines(metrics)]
    assert lines[1].startswith("  t_rel -   r_rel -   ATE ") and f"path x{metrics['path_length_ratio']:.3f}" in lines[1]
    assert "stretches of 10 m or more" in lines[2] and f"only {metrics['path_length_m']:.1f} m" in lines[2]
    assert f"trajectory plot: {(tmp_path / 'run' / 'trajectory.png').resolve()}" in out
    assert "3 frame pairs in " in err and "0 without estimate" in err and "{" not in out


def test_run_json_prints_the_metrics_line_for_scripts(capsys, sample_root, tmp_path):
    out, _ = _run(capsys, sample_root, tmp_path / "run", "--json", frames=12)  # ~13 m: one 10 m segment fits
    printed = json.loads(out)
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert tuple(printed) == JSON_METRICS and printed == {name: metrics[name] for name in JSON_METRICS}
    assert printed["t_rel_percent"] is not None and 0.9 < printed["path_length_ratio"] < 1.1


def test_run_without_ground_truth_says_so(capsys, sample_root, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(sample_root / "sequences", root / "sequences")  # no poses/06.txt
    out, _ = _run(capsys, root, tmp_path / "run")
    assert "no ground-truth poses for this sequence" in out.splitlines()[1]
    out, _ = _run(capsys, root, tmp_path / "json", "--json")
    assert out == ""  # no metrics, no JSON line


def test_demo_prints_the_same_summary_over_the_bundled_sample(capsys, tmp_path):
    assert main(["demo", "--out", str(tmp_path / "demo"), "--quiet"]) == 0
    out = capsys.readouterr().out.splitlines()
    metrics = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    assert out[0].startswith("KITTI odometry 06, frames 0-50 (bundled sample)")
    assert out[1] == f"  {metrics_lines(metrics)[0]}" and len(metrics_lines(metrics)) == 1  # t_rel measured
    assert f"t_rel {metrics['t_rel_percent']:.2f} %" in out[1] and "(segments 10, 20, 30, 40, 50 m)" in out[1]
    assert any(line.startswith("  inlier overlays: inliers_") for line in out)


def test_skipped_frames_are_read_from_the_pairs_reasons():
    reasons = [None, "frame 2 skipped: unreadable image x.png (pose held from the previous frame; ...)",
               "RANSAC found no consensus", "frame 1: no readable frame before it to pair with (frame 0: bad)"]
    assert skipped_frame_warnings(reasons) == [f"warning: {reasons[1]}", f"warning: {reasons[3]}"]


def test_a_missing_t_rel_with_a_long_path_gives_the_evaluations_reason():
    lines = metrics_lines({"t_rel_percent": None, "path_length_m": 80.0, "lengths": [10.0],
                           "reason": "no segment fits: every 10 frames"})
    assert lines[1] == "no t_rel or r_rel: no segment fits: every 10 frames"
