"""KITTI odometry layout reader.

``ROOT/sequences/SS/image_0, image_1`` (grey) or ``image_2, image_3`` (colour), ``calib.txt``,
optional ``times.txt``, optional ground truth ``ROOT/poses/SS.txt``. Frame files may start at
any index; ground-truth rows are matched to frames by index when the pose file covers them. A pose
file that covers only some of the frames is ignored with a warning (the run goes on without metrics).

An unreadable frame raises ``ImageError`` from ``KittiSequence.frame`` and is recorded in
``KittiSequence.unreadable``; with ``skip_unreadable`` set, ``egomotion.pipeline.estimate_sequence``
bridges over it instead of stopping (docs/architecture.md, "Unreadable frames"). Its message names the file
relative to the dataset root (``sequences/06/image_0/000002.png``), for the CLI and the service alike.

``confine_to`` (the service's data root, or a job's upload folder) makes every file the reader opens be checked,
links followed, to lie inside that folder at the moment it is opened (``OutsideRootError`` otherwise): the
sequence folder, calibration, timestamps, ground truth and every frame, when the sequence is opened and again
whenever a frame is read.
"""
from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from ..camera import Camera
from ..images import ImageError, check_frame_pixels, read_image
from ..poses import read_kitti_poses
from .base import DatasetError, StereoFrame, skipped_pair_reason, truncation, window_slice

CAMERA_PAIRS = {"gray": ("image_0", "image_1", "P0", "P1"), "color": ("image_2", "image_3", "P2", "P3")}
_FRAME = re.compile(r"^(\d+)\.(png|jpg|jpeg)$", re.IGNORECASE)

log = logging.getLogger(__name__)


class OutsideRootError(DatasetError):
    """A file of the sequence resolves (through a link) outside the folder it is confined to."""


def confined(path: Path, root: Path | None) -> Path:
    """``path`` itself, after checking (links followed) that it lies inside ``root``; no check without a root.

    Called right before each open, so a link swapped in after the sequence was accepted is refused too."""
    if root is not None and not Path(path).resolve().is_relative_to(root):
        raise OutsideRootError(f"{path} links outside the data root (refused)")
    return path


@dataclass
class KittiSequence:
    """A KITTI odometry sequence on disk (lazy: images are read on access)."""

    root: Path
    sequence: str
    left_paths: list[Path]
    right_paths: list[Path]
    frame_indices: list[int]
    camera: Camera
    timestamps: list[float] | None = None
    gt_poses: np.ndarray | None = None  # (N, 4, 4), aligned with the frames, first frame's pose first
    cameras: str = "gray"
    meta: dict = field(default_factory=dict)
    # True: a frame that raises ImageError is skipped and bridged over by estimate_sequence (egomotion run);
    # False (the benchmarks, a direct caller): it stops the run. The service bridges over it too (one policy).
    skip_unreadable: bool = False
    # Frame index -> what was wrong with it (naming the file), filled in by frame() as it meets them.
    unreadable: dict[int, str] = field(default_factory=dict, compare=False, repr=False)
    # Every file read must resolve inside this folder (resolved), checked as it is opened; None: no check.
    confine_to: Path | None = None
    # Frames with more pixels are refused from their header, before decoding (FrameTooLargeError); None: any size.
    max_pixels: int | None = None

    def __len__(self) -> int:
        return len(self.left_paths)

    def frame(self, i: int, right: bool = True) -> StereoFrame:
        """The ``i``-th frame of the sequence (position, not file index); ``right=False`` leaves the right
        image unread (``StereoFrame.right`` is None).

        Raises ``ImageError`` naming the file for an unreadable or wrongly sized image, after recording
        the problem in ``unreadable`` (so that whoever skips the frame can report it)."""
        try:
            return self._read_frame(i, right)
        except ImageError as error:
            # named relative to the dataset root: what the user gave, never the server's own folders
            message = str(error).replace(f"{self.root}{os.sep}", "")
            self.unreadable[self.frame_indices[i]] = message
            raise ImageError(message) from None

    def _read_frame(self, i: int, with_right: bool = True) -> StereoFrame:
        left = read_image(confined(self.left_paths[i], self.confine_to), self.max_pixels)
        right = read_image(confined(self.right_paths[i], self.confine_to), self.max_pixels) if with_right else None
        if right is not None and left.shape[:2] != right.shape[:2]:
            raise ImageError(
                f"frame {self.frame_indices[i]}: left {left.shape[1]}x{left.shape[0]} and right "
                f"{right.shape[1]}x{right.shape[0]} differ in size"
            )
        if (left.shape[1], left.shape[0]) != self.camera.size:
            raise ImageError(
                f"{self.left_paths[i]}: size {left.shape[1]}x{left.shape[0]} differs from the sequence's "
                f"{self.camera.width}x{self.camera.height}"
            )
        stamp = self.timestamps[i] if self.timestamps else None
        return StereoFrame(self.frame_indices[i], left, right, stamp)

    def skipped_pair_reason(self, i: int) -> str:
        """The ``reason`` of the ``no_estimate`` motion of the pair (``i``-1, ``i``) when frame ``i`` is
        unreadable, or when no frame before it was readable (what motion.csv shows)."""
        return skipped_pair_reason(self.frame_indices, self.unreadable, i)

    def __iter__(self) -> Iterator[StereoFrame]:
        for i in range(len(self)):
            yield self.frame(i)

    def truncated(self, max_frames: int | None) -> "KittiSequence":
        """The first ``max_frames`` frames (all when ``None``)."""
        part = truncation(len(self), max_frames)
        return self if part is None else self.window(part.start, part.stop)

    def window(self, start: int, stop: int, step: int = 1) -> "KittiSequence":
        """Frames ``start .. stop-1`` (positions; every ``step``-th: pairs ``step`` frames apart, a faster drive
        for robustness benchmarks) as a sequence of their own, with the same settings; its ``unreadable`` starts
        empty."""
        part = window_slice(len(self), start, stop, step)
        return KittiSequence(
            self.root, self.sequence, self.left_paths[part], self.right_paths[part], self.frame_indices[part],
            self.camera, self.timestamps[part] if self.timestamps else None,
            None if self.gt_poses is None else self.gt_poses[part], self.cameras, dict(self.meta),
            self.skip_unreadable, confine_to=self.confine_to, max_pixels=self.max_pixels,
        )


def _missing_sequence(root: Path, sequence: str) -> str:
    """Why ``ROOT/sequences/SEQUENCE`` is not there: no such root, a root that is no KITTI odometry root, or a
    sequence it lacks (naming those it has)."""
    if not root.is_dir():
        return f"data root not found: {root} (give the folder that holds sequences/)"
    if not (root / "sequences").is_dir():
        return f"{root} is not a KITTI odometry root: it has no sequences/ folder"
    found = sorted(p.name for p in (root / "sequences").iterdir() if p.is_dir() and not p.name.startswith("."))
    return (f"sequence {sequence!r} not found in {root / 'sequences'} (it has "
            f"{', '.join(found) if found else 'no sequence'})")


def _list_frames(folder: Path, confine_to: Path | None = None) -> dict[int, Path]:
    if not confined(folder, confine_to).is_dir():
        raise DatasetError(f"image folder not found: {folder}")
    frames = {}
    for path in folder.iterdir():
        match = _FRAME.match(path.name)
        if match:
            frames[int(match.group(1))] = confined(path, confine_to)
    return frames


def open_kitti_sequence(root: str | Path, sequence: str, cameras: str = "auto",
                        ground_truth: bool = True, confine_to: str | Path | None = None,
                        max_pixels: int | None = None) -> KittiSequence:
    """Open ``ROOT/sequences/SEQUENCE``; ``cameras`` is ``gray``, ``color`` or ``auto`` (gray if present).
    ``ground_truth=False`` never opens the pose file (training and adaptation must not read it).
    ``confine_to``: every file must resolve inside this folder (``OutsideRootError``), here and at every read.
    ``max_pixels``: the largest frame (``FrameTooLargeError`` from its header, here for the first readable frame
    and at every read)."""
    root = Path(root)
    inside = None if confine_to is None else Path(confine_to).resolve()
    seq_dir = root / "sequences" / sequence
    if not confined(seq_dir, inside).is_dir():
        raise DatasetError(_missing_sequence(root, sequence))
    if cameras == "auto":
        cameras = "gray" if (seq_dir / "image_0").is_dir() else "color"
    if cameras not in CAMERA_PAIRS:
        raise DatasetError(f"cameras must be gray, color or auto, got {cameras!r}")
    left_name, right_name, p_left, p_right = CAMERA_PAIRS[cameras]
    left, right = _list_frames(seq_dir / left_name, inside), _list_frames(seq_dir / right_name, inside)
    if not left:
        raise DatasetError(f"no frames in {seq_dir / left_name}")
    if len(left) != len(right) or set(left) != set(right):
        only_left = sorted(set(left) - set(right))[:5]
        only_right = sorted(set(right) - set(left))[:5]
        raise DatasetError(
            f"{seq_dir}: {len(left)} left and {len(right)} right frames do not pair up "
            f"(left only: {only_left}, right only: {only_right})"
        )
    indices = sorted(left)
    if len(indices) < 2:
        raise DatasetError(f"{seq_dir}: need at least 2 frames, found {len(indices)}")
    width, height = _frame_size((left[i] for i in indices), max_pixels)
    camera = Camera.from_kitti_calib(confined(seq_dir / "calib.txt", inside), width, height, p_left, p_right)

    timestamps = None
    times_file = seq_dir / "times.txt"
    if confined(times_file, inside).is_file():
        all_times = [float(v) for v in times_file.read_text().split()]
        if all_times and indices[-1] < len(all_times):
            timestamps = [all_times[i] for i in indices]

    gt = _ground_truth(confined(root / "poses" / f"{sequence}.txt", inside), indices) if ground_truth else None
    return KittiSequence(
        root, sequence, [left[i] for i in indices], [right[i] for i in indices], indices, camera,
        timestamps, gt, cameras, confine_to=inside, max_pixels=max_pixels,
    )


def _frame_size(paths: Iterator[Path], max_pixels: int | None = None) -> tuple[int, int]:
    """(width, height) of the first readable image: one corrupt first frame must not stop the whole sequence
    (it is skipped like any other unreadable frame). ``ImageError`` when none is readable; with ``max_pixels``,
    ``FrameTooLargeError`` for a frame declaring more pixels in its header (checked before decoding)."""
    first = None
    for path in paths:
        if max_pixels is not None:
            from ..image_headers import declared_image_size

            with open(path, "rb") as file:
                head = file.read(64 * 1024)  # PNG's IHDR is at the start; a JPEG's SOF within its first markers
            check_frame_pixels(declared_image_size(head), max_pixels, str(path))
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is not None:
            if max_pixels is not None:  # a format without a header we read: checked once decoded
                check_frame_pixels((image.shape[1], image.shape[0]), max_pixels, str(path))
            return image.shape[1], image.shape[0]
        first = first or path
    raise ImageError(f"unreadable image (corrupt or not an image): {first}, and no other left image of the "
                     f"sequence is readable either")


def _ground_truth(pose_file: Path, indices: list[int]) -> np.ndarray | None:
    """The ground-truth poses of the frames ``indices``, or None when there is no pose file or it covers
    only some of the frames (a warning says so: the run goes on, without metrics)."""
    if not pose_file.is_file():
        return None
    all_gt = read_kitti_poses(pose_file)
    if indices[-1] < len(all_gt):
        return all_gt[indices]
    if len(all_gt) == len(indices):
        return all_gt  # pose file written for exactly these frames
    covered = sum(i < len(all_gt) for i in indices)
    # Why not metrics on the covered frames: gt_poses is frame-aligned for every consumer (write_results,
    # the report, the benchmarks); a shorter array would break them. A clear warning and no metrics instead.
    log.warning("%s: %d poses cover %d of the %d frames %d..%d: running without ground truth (no metrics.json)",
                pose_file, len(all_gt), covered, len(indices), indices[0], indices[-1])
    return None
