"""Exact driving conditions made from one stereo sequence: faster drives, mirrored worlds, a car reversing.

A :class:`Condition` transforms a sequence's images, calibration, timestamps and ground truth together, so that
the result is again a rectified stereo sequence with exact ground truth:

* ``frame_step`` k: every k-th frame, so each pair spans k frames (a drive k times as fast; KITTI's ~1 m a frame
  at k = 2, 3 is highway speed). Timestamps keep their values (the camera runs at 1/k of the rate).
* ``mirrored``: both images flipped left-right and the cameras swapped. The new left image is the old right one
  mirrored: the image of the mirrored world (x -> -x) seen from the old right camera, whose partner (the old left
  camera, mirrored) sits ``baseline`` to its right, so the pair is rectified with the same baseline. Its principal
  point is ``cx' = W - 1 - cx`` (pixel centres ``u -> W - 1 - u``); fx, fy, cy and the baseline stay. Its ground
  truth is the right camera's trajectory (the left one moved by the baseline, ``T_t @ B``), conjugated by
  ``M = diag(-1, 1, 1)``: ``M B^-1 T_0^-1 T_t B M``. A left turn becomes a right turn.
* ``reversed``: the frames in the opposite order, a car reversing down the same road: the relative motions
  invert, ``T'_j = T_{N-1}^-1 T_{N-1-j}``; timestamps are played back with the same intervals.

The transforms commute (mirroring conjugates every pose by one fixed transform), so :func:`apply_condition` may
compose them in any order. The sequence's ground truth is taken as its left image camera's, as everywhere in the
project (KITTI's colour pair: camera 0's, about 6 cm from camera 2; the offset's effect is ``|R - I| * 0.06 m``
over a segment).
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import Camera
from .kitti import KittiSequence, open_kitti_sequence
from .kitti_writer import write_kitti_sequence

MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])  # x -> -x: the mirrored world, homogeneous


class ConditionError(ValueError):
    """A condition that cannot be made from the sequence (a bad frame step, too few frames, no ground truth)."""


@dataclass(frozen=True)
class Condition:
    """How a sequence is played: pairs ``frame_step`` frames apart, mirrored (left-right, cameras swapped), and
    backwards (see the module doc)."""

    frame_step: int = 1
    mirrored: bool = False
    reversed: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.frame_step, int) or self.frame_step < 1:
            raise ConditionError(f"frame_step must be an integer >= 1, got {self.frame_step!r}")

    @property
    def label(self) -> str:
        """A short name: ``k2``, ``k1 mirrored``, ``k3 mirrored reversed``."""
        return " ".join([f"k{self.frame_step}"] + ["mirrored"] * self.mirrored + ["reversed"] * self.reversed)


def wide_conditions(frame_steps: tuple[int, ...] = (1, 2, 3), mirrored: tuple[bool, ...] = (False, True),
                    reversed_: tuple[bool, ...] = (False, True)) -> list[Condition]:
    """Every combination of the frame steps, mirrored or not and forwards or backwards (the plain clip first)."""
    return [Condition(k, m, r) for k in frame_steps for m in mirrored for r in reversed_]


def mirror_images(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mirrored pair: (the right image flipped left-right, the left image flipped left-right)."""
    return np.ascontiguousarray(np.asarray(right)[:, ::-1]), np.ascontiguousarray(np.asarray(left)[:, ::-1])


def mirror_camera(camera: Camera) -> Camera:
    """The mirrored pair's camera: ``cx' = W - 1 - cx``, everything else unchanged."""
    return Camera(fx=camera.fx, fy=camera.fy, cx=camera.width - 1 - camera.cx, cy=camera.cy,
                  baseline=camera.baseline, width=camera.width, height=camera.height)


def mirror_poses(poses: np.ndarray, baseline: float) -> np.ndarray:
    """The mirrored pair's left-camera poses from the original left camera's ``poses`` ((N, 4, 4),
    camera-to-world): the right camera's trajectory rebased on its first frame, conjugated by ``diag(-1, 1, 1)``."""
    poses = _check_poses(poses)
    offset = np.eye(4)
    offset[0, 3] = baseline  # the right camera in the left camera's frame
    right = np.linalg.inv(poses[0] @ offset) @ poses @ offset
    return MIRROR @ right @ MIRROR


def reverse_poses(poses: np.ndarray) -> np.ndarray:
    """The poses of the frames played backwards, rebased on the new first frame (the old last one)."""
    poses = _check_poses(poses)
    return np.linalg.inv(poses[-1]) @ poses[::-1]


def reverse_times(times: np.ndarray) -> np.ndarray:
    """Timestamps of the frames played backwards: the same start and the same intervals, in reverse order."""
    times = np.asarray(times, dtype=np.float64)
    return times[0] + (times[-1] - times[::-1])


def frame_positions(count: int, condition: Condition) -> list[int]:
    """Positions (0-based) of the source frames the condition plays, in playing order."""
    positions = list(range(0, count, condition.frame_step))
    if len(positions) < 2:
        raise ConditionError(f"{count} frames every {condition.frame_step} leave fewer than 2 frames")
    return positions[::-1] if condition.reversed else positions


def condition_poses(poses: np.ndarray, condition: Condition, baseline: float) -> np.ndarray:
    """The ground truth (left camera, camera-to-world, first frame the identity) of the frames the condition
    plays, from the source's ``poses``."""
    poses = _check_poses(poses)
    chosen = poses[list(range(0, len(poses), condition.frame_step))]
    chosen = np.linalg.inv(chosen[0]) @ chosen
    if condition.reversed:
        chosen = reverse_poses(chosen)
    return mirror_poses(chosen, baseline) if condition.mirrored else chosen


def condition_camera(camera: Camera, condition: Condition) -> Camera:
    """The played pair's calibration."""
    return mirror_camera(camera) if condition.mirrored else camera


def condition_times(times: np.ndarray, condition: Condition) -> np.ndarray:
    """The played frames' timestamps (increasing)."""
    chosen = np.asarray(times, dtype=np.float64)[:: condition.frame_step]
    return reverse_times(chosen) if condition.reversed else chosen


def apply_condition(sequence: KittiSequence, condition: Condition, root: str | Path | None = None) -> KittiSequence:
    """``sequence`` played under ``condition``, written in the KITTI layout under ``root`` (a new temporary folder
    when None; the caller removes it) and opened again: unmirrored images are linked, mirrored ones written as
    lossless PNG; calibration, timestamps (KITTI's 10 Hz where the sequence has none) and ground truth transformed
    with them. ``ConditionError`` for a sequence without ground truth or too short for the frame step."""
    if sequence.gt_poses is None:
        raise ConditionError(f"sequence {sequence.sequence}: conditions need ground truth (poses/"
                             f"{sequence.sequence}.txt covering every frame)")
    positions = frame_positions(len(sequence), condition)
    root = Path(tempfile.mkdtemp(prefix="egomotion-condition-")) if root is None else Path(root)
    times = (np.asarray(sequence.timestamps, dtype=np.float64) if sequence.timestamps
             else 0.1 * np.asarray(sequence.frame_indices, dtype=np.float64))

    def frames():
        for i in positions:
            if not condition.mirrored:
                yield sequence.left_paths[i], sequence.right_paths[i]
            else:
                frame = sequence.frame(i)
                yield mirror_images(frame.left, frame.right)

    write_kitti_sequence(root, sequence.sequence, frames(), condition_camera(sequence.camera, condition),
                         condition_poses(sequence.gt_poses, condition, sequence.camera.baseline),
                         condition_times(times, condition), sequence.cameras)
    return open_kitti_sequence(root, sequence.sequence, sequence.cameras)


def _check_poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) < 1:
        raise ConditionError(f"poses must be an (N, 4, 4) array, got shape {poses.shape}")
    return poses
