"""The pieces every sequence reader shares: its errors, its frame type, its window and skipped-pair rules."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class DatasetError(ValueError):
    """A sequence folder is missing a needed file or is inconsistent."""


class InputError(DatasetError):
    """An input (bag, folder, calibration) is not what the reader expected: the message says what was expected
    and what was found."""


@dataclass
class StereoFrame:
    """One rectified stereo pair and its frame index and timestamp (seconds, if known)."""

    index: int
    left: np.ndarray
    right: np.ndarray | None  # None when read with right=False (a front end that needs the left image only)
    timestamp: float | None = None


def skipped_pair_reason(frame_indices: list[int], unreadable: dict[int, str], i: int) -> str:
    """The ``reason`` of the ``no_estimate`` motion of the pair (``i``-1, ``i``) when frame ``i`` is unreadable, or
    when no frame before it was readable (what motion.csv shows)."""
    index = frame_indices[i]
    if index in unreadable:
        return (f"frame {index} skipped: {unreadable[index]} (pose held from the previous frame; "
                f"the next readable frame is paired across it)")
    before = frame_indices[i - 1]  # unreadable too, like every frame before it
    return (f"frame {index}: no readable frame before it to pair with "
            f"(frame {before}: {unreadable.get(before, 'not read')})")


def window_slice(length: int, start: int, stop: int, step: int = 1) -> slice:
    """The positions ``start .. stop-1``, every ``step``-th, of a sequence of ``length`` frames; ``DatasetError``
    when they are not inside it or leave fewer than 2 frames."""
    if not 0 <= start < stop <= length:
        raise DatasetError(f"window {start}..{stop} is not inside the sequence's {length} frames")
    if step < 1 or len(range(start, stop, step)) < 2:
        raise DatasetError(f"window {start}..{stop} every {step} frames leaves fewer than 2 frames")
    return slice(start, stop, step)


def truncation(length: int, max_frames: int | None) -> slice | None:
    """The slice of the first ``max_frames`` frames of a sequence of ``length``, None for all of them."""
    if max_frames is None or max_frames >= length:
        return None
    if max_frames < 2:
        raise DatasetError(f"max_frames must be at least 2, got {max_frames}")
    return slice(0, max_frames)
