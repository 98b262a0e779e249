"""The working sizes of the classical front end: how far its images are halved, where DIS's pyramid starts,
how much of the border it may crop, and maps brought between sizes."""
from __future__ import annotations

import math

import cv2
import numpy as np


def halvings(width: int, max_width: int | None) -> int:
    """How many times an image this wide is halved to be at most ``max_width`` wide (0 for None)."""
    scale = 0
    while max_width is not None and width / 2 ** scale > max_width:
        scale += 1
    return scale


def halved_size(width: int, height: int, scale: int) -> tuple[int, int]:
    """(width, height) of an image halved ``scale`` times (rounded)."""
    return (width, height) if scale == 0 else (int(round(width / 2 ** scale)), int(round(height / 2 ** scale)))


def resize_disparity(disparity: np.ndarray, valid: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A disparity map and its validity brought to ``size`` (width, height), in that size's pixels: bilinear over
    the valid pixels only, valid where every pixel it interpolates from is."""
    width = size[0]
    weight = valid.astype(np.float32)
    both = cv2.resize(cv2.merge((disparity * weight, weight)), size, interpolation=cv2.INTER_LINEAR)
    resized_valid = both[..., 1] > 0.999
    resized = both[..., 0]
    resized *= np.float32(width / disparity.shape[1])
    resized[~resized_valid] = 0.0
    return np.ascontiguousarray(resized), resized_valid


def dis_coarsest_scale(width: int, height: int, patch_size: int) -> int:
    """The coarsest pyramid level OpenCV's DIS starts from on an image this size (its ``calc``: the level where
    the longer side still spans about 4 patches, and the shorter one at least one patch). Large residual flows are
    found there: each level fewer halves the largest displacement DIS recovers."""
    return min(int(math.log(max(width, height) / (4.0 * patch_size)) / math.log(2.0) + 0.5),
               int(math.log(min(width, height) / patch_size) / math.log(2.0)))


def inset_keeping_pyramid(width: int, height: int, inset: int, patch_size: int) -> tuple[int, int]:
    """(rows, columns) to leave out on each side, at most ``inset``, of a crop on which DIS keeps the whole image's
    coarsest pyramid level: the shorter side's inset shrinks first (at 448x128 the 128 rows are exactly 16 patches
    of 8, the least that level needs), then the longer side's."""
    full = dis_coarsest_scale(width, height, patch_size)
    insets = [inset, inset]  # rows, columns

    def level() -> int:
        return dis_coarsest_scale(width - 2 * insets[1], height - 2 * insets[0], patch_size)

    for side in ((0, 1) if height <= width else (1, 0)):
        while insets[side] > 0 and level() < full:
            insets[side] -= 1
    return insets[0], insets[1]


def inside_border(height: int, width: int, margin: int) -> np.ndarray:
    """True at least ``margin`` pixels away from every image side (all False if nothing is)."""
    inside = np.zeros((height, width), dtype=bool)
    if 2 * margin < min(height, width):
        inside[margin:height - margin, margin:width - margin] = True
    return inside
