"""benchmarks.stream_adapt's choice of conditions: labels parsed as ``Condition.label`` writes them, a bad clip or
condition refused by the parser, and a ring that leaves no measurable frames refused before any worker starts."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from benchmarks.common import REPO
from benchmarks.stream_adapt import check_ring, evaluate, load_clip, parse_conditions, run, summarise, summary_text
from egomotion.data.conditions import Condition, ConditionError, wide_conditions
from egomotion.data.kitti import open_kitti_sequence


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "benchmarks.stream_adapt", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)


def test_condition_labels_parse_back_to_their_conditions_and_bad_ones_are_named():
    every = wide_conditions((1, 2, 3))
    assert parse_conditions(",".join(c.label for c in every)) == every
    assert parse_conditions(" k2 reversed mirrored ") == [Condition(2, mirrored=True, reversed=True)]
    for bad in ("k0", "2", "k1 sideways", "k1 mirrored mirrored", ""):
        with pytest.raises(ValueError, match="write it as k<step>"):
            parse_conditions(bad)
    with pytest.raises(ValueError, match="given twice: k1"):
        parse_conditions("k1,k2,k1")


def test_the_command_line_refuses_an_unknown_clip_and_a_malformed_condition():
    unknown = _cli("--clip", "07")
    assert unknown.returncode == 2 and "--clip: invalid choice: '07'" in unknown.stderr
    malformed = _cli("--conditions", "k1,k2 upside-down")
    assert malformed.returncode == 2 and "'k2 upside-down'" in malformed.stderr


def test_a_ring_that_leaves_no_measured_remainder_stops_the_run_naming_the_condition(sample_root, tmp_path):
    played = load_clip(sample_root, 51, "06", Condition(2), tmp_path / "k2")
    assert len(played.images) == 26 and played.gt.shape == (26, 4, 4) and played.label == "06 k2"
    check_ring(played, 12)  # 14 pairs after the ring: more than 10 m of 06
    with pytest.raises(ConditionError, match="06 k2 has 26 frames: a ring of --adapt-frames 24 leaves 2"):
        check_ring(played, 24)
    # refused before any router or worker starts: the plain clip passes, its k2 condition does not
    with pytest.raises(ConditionError, match="06 k2 has 26 frames: a ring of --adapt-frames 40 leaves 0"):
        run(["--clip", "06", "--data", str(sample_root), "--conditions", "k1,k2", "--adapt-frames", "40"])


def _drifting(gt: np.ndarray, metres: float) -> np.ndarray:
    poses = gt.copy()
    poses[:, 0, 3] += np.linspace(0.0, metres, len(gt))  # a sideways drift growing over the drive
    return poses


def _result(label: str, gt: np.ndarray, before_m: float, after_m: float | None) -> dict:
    """A condition's figures as adapt_condition returns them; ``after_m`` None: the round kept the weights."""
    before = evaluate(gt, _drifting(gt, before_m), 1, 24)
    after = before if after_m is None else evaluate(gt, _drifting(gt, after_m), 1, 24)
    t = {"drive": 1.0, "after_ring": before.t_rel_percent}
    return {"condition": label, "frames": len(gt), "round_wall_s": 1.0, "segments_after_ring": before.num_segments,
            "frames_per_s": {"off": 20.0, "on_before_round": 20.0, "on_during_round": 15.0},
            "round": {"outcome": "kept" if after_m is None else "swapped", "photometric_before": 0.2,
                      "photometric_after": 0.19},
            "t_rel_percent": {"off": t, "adapted": None if after_m is None else {"drive": 1.0,
                                                                                 "after_ring": after.t_rel_percent}},
            "metrics": {"before": before, "after": after}}


def test_the_pooled_line_counts_a_kept_round_with_the_old_weights_and_names_a_swap_that_made_the_worst(
        sample_root):
    gt = open_kitti_sequence(sample_root, "06").gt_poses
    results = [_result("better", gt, 2.0, 0.5), _result("worse", gt, 1.0, 3.0), _result("kept", gt, 1.5, None),
               {"condition": "no round", "frames": len(gt), "round": None}]
    rows, pooled = summarise(results)
    assert [r[0] for r in rows] == ["better", "worse", "kept", "no round"] and rows[3][3] == "no round ended"
    assert rows[2][5:7] == ["1.00 -> 1.00", f"{results[2]['metrics']['before'].t_rel_percent:.2f} -> "
                                            f"{results[2]['metrics']['before'].t_rel_percent:.2f}"]
    before, after = pooled["before"], pooled["after"]
    assert before["conditions"] == after["conditions"] == 3
    assert before["segments"] == 3 * results[0]["segments_after_ring"] > 0
    assert before["worst_condition"] == "better" and after["worst_condition"] == "worse"
    assert after["worst_t_rel_percent"] == results[1]["metrics"]["after"].t_rel_percent
    t_before = [r["metrics"]["before"].t_rel_percent for r in results[:3]]
    assert min(t_before) < before["t_rel_percent"] < max(t_before)
    text = summary_text(rows, pooled, 24)
    assert "t_rel % f24-end" in text and f"worst condition before: better {before['worst_t_rel_percent']:.2f}" in text


def test_with_probation_a_rolled_back_swap_counts_with_the_old_weights_and_a_passed_one_with_the_new(sample_root):
    gt = open_kitti_sequence(sample_root, "06").gt_poses
    rolled, passed = _result("rolled", gt, 1.0, 3.0), _result("passed", gt, 2.0, 0.5)
    rolled["probation"] = {"verdict": "rolled_back", "frames": [24, 47], "pose_previous": 0.1, "pose_swapped": 0.2}
    passed["probation"] = {"verdict": "passed", "frames": [24, 47], "pose_previous": 0.2, "pose_swapped": 0.1}
    rows, pooled = summarise([rolled, passed, _result("kept", gt, 1.5, None)])
    assert [r[8] for r in rows] == ["rolled_back", "passed", "-"]
    after, probation = pooled["after"], pooled["with_probation"]
    assert after["worst_condition"] == "rolled" and probation["worst_condition"] == "kept"
    assert probation["t_rel_percent"] < after["t_rel_percent"]  # the rollback undid the swap that made it worse
    assert probation["conditions"] == after["conditions"] == 3
    assert f"with probation's rollbacks: {probation['t_rel_percent']:.2f}" in summary_text(rows, pooled, 24)
