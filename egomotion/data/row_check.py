"""Do the rectified rows line up? Sparse corners of the left image tracked into the right one (pyramidal
Lucas-Kanade, checked back again) must land on the same row: a bad calibration shows as a vertical offset."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..images import ImageError, to_gray
from .sequence import StereoSequence

ROW_OFFSET_LIMIT_PX = 1.0  # a median vertical offset above this: the rectification is off


@dataclass(frozen=True)
class RowCheck:
    """The median vertical offset (px, at the frames' native size) of ``matches`` left-right matches over the
    frames ``checked``."""

    offset_px: float
    matches: int
    checked: list[int]

    @property
    def aligned(self) -> bool:
        return self.offset_px <= ROW_OFFSET_LIMIT_PX

    def warning(self) -> str | None:
        """The warning to show when the rows do not line up, else None."""
        if self.aligned:
            return None
        return (f"rectified rows do not line up: median vertical offset {self.offset_px:.2f} px between left and "
                f"right ({self.matches} sparse matches in frames {', '.join(map(str, self.checked))}; expected at "
                f"most {ROW_OFFSET_LIMIT_PX:g} px): check the calibration (left/right order, R, T or P)")


def vertical_offsets(left: np.ndarray, right: np.ndarray, corners: int = 300) -> np.ndarray:
    """|dy| (px) of left corners tracked into the right image that track back to where they started (0.5 px)."""
    left, right = to_gray(left), to_gray(right)
    points = cv2.goodFeaturesToTrack(left, corners, 0.01, max(4, left.shape[1] // 100))
    if points is None:
        return np.zeros(0)
    window = (21, 21)
    there, ok, _ = cv2.calcOpticalFlowPyrLK(left, right, points, None, winSize=window, maxLevel=3)
    back, ok_back, _ = cv2.calcOpticalFlowPyrLK(right, left, there, None, winSize=window, maxLevel=3)
    good = (ok[:, 0] == 1) & (ok_back[:, 0] == 1) & (np.linalg.norm((back - points)[:, 0], axis=1) < 0.5)
    return np.abs((there - points)[good, 0, 1])


def check_rows(sequence: StereoSequence, frames: int = 3) -> RowCheck | None:
    """Check ``frames`` frames spread over ``sequence`` (unreadable ones passed over); None when no match was
    found at all (textureless frames: nothing to judge)."""
    positions = sorted(set(np.linspace(0, len(sequence) - 1, num=min(frames, len(sequence)), dtype=int).tolist()))
    offsets, checked = [], []
    for i in positions:
        try:
            frame = sequence.frame(i)
        except ImageError:
            sequence.unreadable.pop(sequence.frame_indices[i], None)  # the run itself reports it when it meets it
            continue
        found = vertical_offsets(frame.left, frame.right)
        if found.size:
            offsets.append(found)
            checked.append(frame.index)
    if not offsets:
        return None
    every = np.concatenate(offsets)
    return RowCheck(float(np.median(every)), int(every.size), checked)
