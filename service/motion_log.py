"""A running job's motions so far, one JSON line per frame pair, so that its trajectory can be shown before
``poses.txt`` exists (the pipeline writes that only at the end).

Each line is a ``MotionRow`` of ``motion.csv`` (``frame`` is frame t+1) plus ``pose``, the first 12 numbers of the
pair's relative pose ``T(t->t+1)`` (KITTI order). Lines are appended in progress order by the job's process and
read by the dashboard while the job runs; a reader may meet a last line still being written and ignores it.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np


def _number(value: float) -> float | None:
    """A finite float, else None (JSON has no NaN)."""
    value = float(value)
    return value if math.isfinite(value) else None


def motion_line(frame: int, motion: Any) -> dict[str, Any]:
    """The log's record of ``motion`` (an ``egomotion.motion.Motion``), the pair ending at frame ``frame``."""
    pose = np.asarray(motion.pose, dtype=np.float64)
    t, w = pose[:3, 3], np.asarray(motion.w, dtype=np.float64)
    return {"frame": int(frame), "status": str(motion.status), "inlier_ratio": _number(motion.inlier_ratio),
            "tx": _number(t[0]), "ty": _number(t[1]), "tz": _number(t[2]),
            "wx": _number(w[0]), "wy": _number(w[1]), "wz": _number(w[2]), "reason": motion.reason or None,
            "timings_ms": {k: round(x, 3) for k, v in (motion.timings_ms or {}).items() if (x := _number(v)) is not None},
            "pose": [None if (x := _number(v)) is None else round(x, 9) for v in pose[:3].reshape(-1)]}


class MotionLog:
    """``motions.jsonl`` of one job: :meth:`append` while it runs, :meth:`read` from anywhere."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def append(self, frame: int, motion: Any) -> None:
        """Add the pair ending at frame ``frame`` (one write of one whole line, flushed at once)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as handle:
            handle.write(json.dumps(motion_line(frame, motion), separators=(",", ":")) + "\n")

    def read(self, limit: int | None = None) -> list[dict[str, Any]]:
        """The whole lines written so far (at most the first ``limit``); [] when there is no log."""
        try:
            text = self.path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            return []
        rows = []
        for line in text.split("\n")[:-1]:  # the part after the last newline is a line still being written
            try:
                rows.append(json.loads(line))
            except ValueError:
                break  # a damaged line: what follows it cannot be placed
            if limit is not None and len(rows) >= limit:
                break
        return rows


def positions(rows: list[dict[str, Any]]) -> list[list[float]]:
    """Top-view camera positions ``[x, z]`` of frame 0 (the origin) and after each logged pair: the poses chained
    as ``egomotion.poses.accumulate`` chains them."""
    from egomotion.poses import accumulate

    relative = []
    for row in rows:
        pose = np.eye(4)
        if None not in row["pose"]:  # a non-finite pose moves nothing, as a pair without an estimate
            pose[:3] = np.asarray(row["pose"], dtype=np.float64).reshape(3, 4)
        relative.append(pose)
    return top_view(accumulate(relative))


def top_view(absolute: np.ndarray) -> list[list[float]]:
    """``[x, z]`` (metres, to 0.1 mm) of each absolute pose ``(N, 4, 4)``: the camera seen from above."""
    return [[round(float(p[0, 3]), 4), round(float(p[2, 3]), 4)] for p in absolute]
