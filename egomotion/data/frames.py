"""The sequence every non-KITTI reader returns: frames from a :class:`FrameStore` (files on disk, messages in a
bag), rectified by a :class:`~egomotion.data.rectify.Rectification`, with the :class:`StereoSequence` interface."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterator, Protocol

import numpy as np

from ..images import ImageError, read_image
from .base import StereoFrame, skipped_pair_reason, truncation, window_slice
from .kitti import confined
from .rectify import Rectification


class FrameStore(Protocol):
    """Where a sequence's raw images are: ``read(k, right)`` decodes the ``k``-th stored left (or right) image as
    ``uint8`` HxW or HxWx3 RGB (``ImageError`` naming it when it cannot)."""

    def read(self, k: int, right: bool) -> np.ndarray: ...


@dataclass(frozen=True)
class FileStore:
    """Images in files (a EuRoC folder, a stereo folder): ``left[k]``, ``right[k]``, each checked to lie inside
    ``confine_to`` as it is opened, and refused above ``max_pixels`` from its header."""

    left: list[Path]
    right: list[Path]
    confine_to: Path | None = None
    max_pixels: int | None = None

    def read(self, k: int, right: bool) -> np.ndarray:
        path = (self.right if right else self.left)[k]
        return read_image(confined(path, self.confine_to), self.max_pixels)


@dataclass
class FrameSequence:
    """A rectified stereo sequence (:class:`egomotion.data.sequence.StereoSequence`) whose frame ``i`` is the
    store's image ``positions[i]``, rectified; ``root`` is the input the user gave, ``sequence`` its name."""

    root: Path
    sequence: str
    store: FrameStore
    positions: list[int]
    frame_indices: list[int]
    rectification: Rectification
    timestamps: list[float] | None = None
    gt_poses: np.ndarray | None = None  # (N, 4, 4), the left rectified camera's, frame-aligned
    meta: dict = field(default_factory=dict)
    skip_unreadable: bool = False
    unreadable: dict[int, str] = field(default_factory=dict, compare=False, repr=False)

    @property
    def camera(self):
        """The rectified camera at the frames' native size."""
        return self.rectification.camera

    def __len__(self) -> int:
        return len(self.positions)

    def frame(self, i: int, right: bool = True) -> StereoFrame:
        """The ``i``-th frame, rectified; ``right=False`` leaves the right image unread. ``ImageError`` (recorded
        in ``unreadable``) for an image that cannot be decoded or is not of the sequence's size."""
        try:
            return self._read(i, right)
        except ImageError as error:
            message = str(error).replace(f"{self.root}/", "")
            self.unreadable[self.frame_indices[i]] = message
            raise ImageError(message) from None

    def _read(self, i: int, with_right: bool) -> StereoFrame:
        images = [self.image(i, right) for right in ((False, True) if with_right else (False,))]
        stamp = self.timestamps[i] if self.timestamps else None
        return StereoFrame(self.frame_indices[i], images[0], images[1] if with_right else None, stamp)

    def image(self, i: int, right: bool = False) -> np.ndarray:
        """The ``i``-th frame's left (or right) image alone, rectified (what training reads, one image at a time)."""
        image = self.store.read(self.positions[i], right)
        if (image.shape[1], image.shape[0]) != self.camera.size:
            raise ImageError(f"frame {self.frame_indices[i]}: {'right' if right else 'left'} image is "
                             f"{image.shape[1]}x{image.shape[0]}, the sequence's frames "
                             f"{self.camera.width}x{self.camera.height}")
        return self.rectification.apply(image, right)

    def skipped_pair_reason(self, i: int) -> str:
        """See :func:`egomotion.data.base.skipped_pair_reason`."""
        return skipped_pair_reason(self.frame_indices, self.unreadable, i)

    def __iter__(self) -> Iterator[StereoFrame]:
        for i in range(len(self)):
            yield self.frame(i)

    def truncated(self, max_frames: int | None) -> "FrameSequence":
        """The first ``max_frames`` frames (all when ``None``)."""
        part = truncation(len(self), max_frames)
        return self if part is None else self.window(part.start, part.stop)

    def window(self, start: int, stop: int, step: int = 1) -> "FrameSequence":
        """Frames ``start .. stop-1`` (every ``step``-th) as a sequence of their own; its ``unreadable`` starts
        empty."""
        part = window_slice(len(self), start, stop, step)
        return replace(self, positions=self.positions[part], frame_indices=self.frame_indices[part],
                       timestamps=self.timestamps[part] if self.timestamps else None,
                       gt_poses=None if self.gt_poses is None else self.gt_poses[part], meta=dict(self.meta),
                       unreadable={})
