"""What every input reader hands the pipeline: a :class:`StereoSequence`.

A KITTI odometry folder (:class:`egomotion.data.kitti.KittiSequence`), a ROS bag, a EuRoC folder and a calibrated
stereo folder (:class:`egomotion.data.frames.FrameSequence`) all end as an object with this interface, rectified
(the reader undistorts and rectifies raw images itself), so that ``egomotion.pipeline``, ``egomotion.odometry`` and
the streaming client never ask where the frames came from.
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..camera import Camera
from .base import StereoFrame


@runtime_checkable
class StereoSequence(Protocol):
    """A rectified stereo sequence, frames read lazily.

    ``root`` is what the user gave (a dataset root, a bag, a folder) and ``sequence`` the sequence's name in it;
    ``camera`` is the rectified camera at the frames' native size; ``frame_indices`` number the frames (file
    indices for KITTI, positions for a bag); ``timestamps`` are seconds on the input's own clock (None where the
    input has none); ``gt_poses`` ``(N, 4, 4)`` are the left rectified camera's poses, frame-aligned, or None.
    ``frame(i)`` raises ``ImageError`` for an unreadable frame after recording it in ``unreadable``;
    ``skip_unreadable`` tells the pipeline to bridge over such frames. ``meta`` says how the input was read
    (its kind, whether it was rectified, unpaired frames)."""

    root: Path
    sequence: str
    camera: Camera
    frame_indices: list[int]
    timestamps: list[float] | None
    gt_poses: np.ndarray | None
    unreadable: dict[int, str]
    skip_unreadable: bool
    meta: dict

    def __len__(self) -> int: ...

    def frame(self, i: int, right: bool = True) -> StereoFrame: ...

    def skipped_pair_reason(self, i: int) -> str: ...

    def window(self, start: int, stop: int, step: int = 1) -> "StereoSequence": ...

    def truncated(self, max_frames: int | None) -> "StereoSequence": ...


KITTI_FRAME_INTERVAL_S = 0.1  # KITTI's cameras run at 10 Hz


def frame_times(sequence: StereoSequence) -> list[float]:
    """The frames' timestamps in seconds on the input's own clock (bag stamps, EuRoC's ns, KITTI's times.txt);
    for an input without one, the frame numbers at KITTI's 10 Hz."""
    if sequence.timestamps:
        return [float(t) for t in sequence.timestamps]
    return [KITTI_FRAME_INTERVAL_S * i for i in sequence.frame_indices]
