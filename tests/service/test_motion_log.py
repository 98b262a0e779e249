"""``service.motion_log``: a running job's motions, appended line by line and read back while it is written."""
from __future__ import annotations

import json

import cv2
import numpy as np

from egomotion.motion import Motion
from egomotion.poses import accumulate
from service.motion_log import MotionLog, positions


def _moving(yaw: float, forward: float) -> Motion:
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]
    pose[:3, 3] = [0.1, 0.0, forward]
    return Motion(status="ok", pose=pose, v=pose[:3, 3].copy(), w=np.array([0.0, yaw, 0.0]), inlier_mask=None,
                  depth=None, inlier_ratio=0.75, timings_ms={"flow": 12.3456, "ransac": 1.0})


def test_lines_read_back_and_positions_chain_the_poses(tmp_path) -> None:
    log = MotionLog(tmp_path / "frames" / "motions.jsonl")
    assert log.read() == [] and positions([]) == [[0.0, 0.0]]  # no log yet: frame 0 at the origin
    motions = [_moving(0.05, 1.2), Motion.no_estimate("too few inliers", (4, 6)), _moving(-0.02, 1.1)]
    for frame, motion in enumerate(motions, start=1):
        log.append(frame, motion)
    rows = log.read()
    assert [r["frame"] for r in rows] == [1, 2, 3] and [r["status"] for r in rows] == ["ok", "no_estimate", "ok"]
    assert rows[1]["reason"] == "too few inliers" and rows[0]["reason"] is None
    assert rows[0]["timings_ms"] == {"flow": 12.346, "ransac": 1.0} and rows[0]["wy"] == 0.05
    expected = accumulate([m.pose for m in motions])
    np.testing.assert_allclose(positions(rows), expected[:, [0, 2], 3], atol=1e-4)
    assert log.read(limit=2) == rows[:2]


def test_a_line_still_being_written_is_not_read(tmp_path) -> None:
    log = MotionLog(tmp_path / "motions.jsonl")
    log.append(1, _moving(0.0, 1.0))
    whole = log.path.read_text()
    with open(log.path, "a") as handle:  # the writer's next line, cut short
        handle.write(json.dumps({"frame": 2, "status": "ok"})[:9])
    assert [r["frame"] for r in log.read()] == [1]
    log.path.write_text(whole + "{not json\n" + whole)  # a damaged line: what follows cannot be placed
    assert [r["frame"] for r in log.read()] == [1]


def test_a_non_finite_pose_moves_nothing(tmp_path) -> None:
    log = MotionLog(tmp_path / "motions.jsonl")
    broken = _moving(0.0, 1.0)
    broken.pose[0, 3] = np.nan
    log.append(1, broken)
    row = log.read()[0]
    assert row["tx"] is None and None in row["pose"]  # valid JSON: no NaN
    assert positions([row]) == [[0.0, 0.0], [0.0, 0.0]]
