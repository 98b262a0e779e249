"""Array inputs of the numpy geometry: converted once, shapes checked with errors that name the input; the pixel
coordinate maps every warp reads."""
from __future__ import annotations

from functools import lru_cache

import numpy as np


def as_array(value, name: str, shape: tuple[int, ...] | None = None, dtype=np.float32) -> np.ndarray:
    """``value`` (a numpy array, or anything with ``__array__``: a CPU torch tensor) as a contiguous array of
    ``dtype``, checked against ``shape`` (``None`` entries match any size). Raises ``ValueError`` naming ``name``."""
    try:
        array = np.ascontiguousarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be an array, got {type(value).__name__} ({exc})") from None
    if shape is not None and (array.ndim != len(shape)
                              or any(want is not None and got != want for got, want in zip(array.shape, shape))):
        wanted = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must be {wanted}, got {tuple(array.shape)}")
    return array


@lru_cache(maxsize=8)
def pixel_coordinates(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's column and row, float32 HxW maps: one read-only pair a size, shared by every caller (a warp's
    ``cv2.remap`` maps are these plus a displacement)."""
    columns, rows = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    columns.flags.writeable = False
    rows.flags.writeable = False
    return columns, rows
