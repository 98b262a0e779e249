"""Writing a stereo sequence in the KITTI odometry layout that ``egomotion.data.kitti`` reads.

``ROOT/sequences/NAME/image_0, image_1`` (grey) or ``image_2, image_3`` (colour), ``calib.txt`` (the rectified
pair's projection rows), ``times.txt``, and ``ROOT/poses/NAME.txt`` (camera-to-world of the left camera, one KITTI
row a frame). Frames are numbered 0, 1, ... in the order given; each image is either an array (written as PNG,
lossless) or the path of an existing image file (linked, not copied).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from ..camera import Camera
from ..poses import write_kitti_poses
from .kitti import CAMERA_PAIRS

ImageSource = np.ndarray | Path


class KittiWriteError(ValueError):
    """The frames, poses and timestamps given do not describe one sequence (counts or values disagree)."""


def calib_text(camera: Camera) -> str:
    """``calib.txt`` for a rectified pair: P0/P2 the left camera, P1/P3 the right one ``baseline`` to its right
    (all four rows, so that a grey and a colour reader both find theirs)."""
    left = np.array([[camera.fx, 0.0, camera.cx, 0.0], [0.0, camera.fy, camera.cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
    right = left.copy()
    right[0, 3] = -camera.fx * camera.baseline
    rows = {"P0": left, "P1": right, "P2": left, "P3": right}
    # repr: the shortest text that reads back as the same float, so the calibration round-trips exactly
    return "".join(f"{key}: {' '.join(repr(float(v)) for v in matrix.reshape(-1))}\n" for key, matrix in rows.items())


def _put_image(source: ImageSource, target: Path) -> None:
    if isinstance(source, Path):
        os.symlink(source.resolve(), target)
        return
    image = np.asarray(source)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise KittiWriteError(f"{target.name}: expected a uint8 HxW or HxWx3 (RGB) image, got {image.dtype} "
                              f"{image.shape}")
    bgr = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(target), bgr):
        raise OSError(f"could not write {target}")


def write_kitti_sequence(root: str | Path, name: str, frames: Iterable[tuple[ImageSource, ImageSource]],
                         camera: Camera, poses: np.ndarray | None = None, times: Sequence[float] | None = None,
                         cameras: str = "gray") -> Path:
    """Write ``frames`` ((left, right) a frame) as sequence ``name`` under ``root`` with ``camera``'s calibration,
    the left camera's ``poses`` ((N, 4, 4) camera-to-world; None: no ground truth) and ``times`` (seconds; None:
    none). ``cameras``: ``gray`` (image_0/1) or ``color`` (image_2/3). Returns the sequence folder; ``root`` must not
    hold the sequence yet. ``KittiWriteError`` when the counts disagree or the times do not increase."""
    if cameras not in CAMERA_PAIRS:
        raise KittiWriteError(f"cameras must be gray or color, got {cameras!r}")
    left_name, right_name, _, _ = CAMERA_PAIRS[cameras]
    seq_dir = Path(root) / "sequences" / name
    for folder in (left_name, right_name):
        (seq_dir / folder).mkdir(parents=True)  # an existing sequence is never overwritten
    count = 0
    for count, (left, right) in enumerate(frames, start=1):
        _put_image(left, seq_dir / left_name / f"{count - 1:06d}.png")
        _put_image(right, seq_dir / right_name / f"{count - 1:06d}.png")
    if count < 2:
        raise KittiWriteError(f"sequence {name}: need at least 2 frames, got {count}")
    (seq_dir / "calib.txt").write_text(calib_text(camera))
    if times is not None:
        times = np.asarray(times, dtype=np.float64)
        if len(times) != count or np.any(np.diff(times) <= 0):
            raise KittiWriteError(f"sequence {name}: {len(times)} timestamps for {count} frames, or not increasing")
        (seq_dir / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    if poses is not None:
        if len(poses) != count:
            raise KittiWriteError(f"sequence {name}: {len(poses)} poses for {count} frames")
        (Path(root) / "poses").mkdir(exist_ok=True)
        write_kitti_poses(Path(root) / "poses" / f"{name}.txt", poses)
    return seq_dir
