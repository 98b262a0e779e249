"""The classical front end's disparity: OpenCV StereoSGBM on the left image, at full size or on halved images."""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ...camera import REFERENCE_WIDTH
from ...geometry.arrays import pixel_coordinates
from .config import SGBM_MODES, ClassicalConfig
from .sizes import halved_size, halvings, resize_disparity


class SgbmDisparity:
    """Left disparity (float32 px, 0 where invalid) and its validity from grey uint8 stereo images; the matcher of
    each width is made once."""

    def __init__(self, config: ClassicalConfig) -> None:
        self.config = config
        self._matchers: dict[int, tuple[cv2.StereoSGBM, int]] = {}

    def _matcher(self, width: int) -> tuple[cv2.StereoSGBM, int]:
        if width not in self._matchers:
            c, s = self.config, width / REFERENCE_WIDTH
            num = max(16, int(math.ceil(c.max_disparity * s / 16.0)) * 16)
            area = c.block_size * c.block_size
            matcher = cv2.StereoSGBM_create(
                minDisparity=0, numDisparities=num, blockSize=c.block_size,
                P1=c.p1_factor * area, P2=c.p2_factor * area, disp12MaxDiff=c.disp12_max_diff,
                preFilterCap=c.pre_filter_cap, uniquenessRatio=c.uniqueness,
                speckleWindowSize=max(0, int(round(c.speckle_window * s * s))), speckleRange=c.speckle_range,
                mode=SGBM_MODES[c.sgbm_mode],
            )
            self._matchers[width] = (matcher, num)
        return self._matchers[width]

    def scale(self, width: int) -> int:
        """How many times SGBM's images are halved at this width: 0 unless wider than ``disparity_max_width``."""
        return halvings(width, self.config.disparity_max_width)

    def disparity(self, left: np.ndarray, right: np.ndarray,
                  size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Left disparity and its validity mask at ``size`` (width, height; None: the images'): SGBM at this size,
        or on the images halved :meth:`scale` times and brought to ``size`` (valid where every pixel it
        interpolates from is)."""
        height, width = left.shape
        size = size or (width, height)
        scale = self.scale(width)
        if scale == 0 and size == (width, height):
            return self._sgbm(left, right)
        small = halved_size(width, height, scale)
        disparity, valid = self._sgbm(cv2.resize(left, small, interpolation=cv2.INTER_AREA),
                                      cv2.resize(right, small, interpolation=cv2.INTER_AREA))
        return (disparity, valid) if small == size else resize_disparity(disparity, valid, size)

    def _sgbm(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        height, width = left.shape
        matcher, num = self._matcher(width)
        # Pad on the left so SGBM also matches the first ``num`` columns (it leaves them invalid otherwise);
        # matches that land in the padding are removed below.
        left_p = cv2.copyMakeBorder(left, 0, 0, num, 0, cv2.BORDER_REPLICATE)
        right_p = cv2.copyMakeBorder(right, 0, 0, num, 0, cv2.BORDER_REPLICATE)
        raw = matcher.compute(left_p, right_p)[:, num:]
        disparity = raw.astype(np.float32) * (1.0 / 16.0)
        valid = (raw > 0) & (disparity <= pixel_coordinates(height, width)[0])  # the match lies inside the right image
        disparity[~valid] = 0.0
        if self.config.disparity_refine_iterations:
            disparity, valid = refine_subpixel(left, right, disparity, valid,
                                               self.config.disparity_refine_window or self.config.block_size,
                                               self.config.disparity_refine_iterations)
        return disparity, valid


def refine_subpixel(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, valid: np.ndarray, window: int,
                    iterations: int, max_step: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """``disparity`` refined below SGBM's sub-pixel interpolation, which pulls matches towards whole pixels (pixel
    locking): per pixel, ``iterations`` Gauss-Newton steps of a 1-D Lucas-Kanade alignment of the right image onto
    the left over a ``window`` x ``window`` box, the box's means removed (a brightness offset between the cameras;
    a gain is not modelled), each step at most ``max_step`` px; where the window has no texture or leaves the
    image the disparity stays as it was."""
    left_f = left.astype(np.float32)
    right_f = right.astype(np.float32)
    gradient = cv2.Sobel(right_f, cv2.CV_32F, 1, 0, ksize=3) * np.float32(0.125)
    height, width = left.shape
    columns, rows = pixel_coordinates(height, width)
    weight = valid.astype(np.float32)
    box = (window, window)

    def mean(image: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(image * weight, -1, box, normalize=False)

    count = np.maximum(mean(np.ones_like(weight)), 1.0)
    refined = disparity.copy()
    for _ in range(iterations):
        x = columns - refined
        warped = cv2.remap(right_f, x, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        slope = cv2.remap(gradient, x, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        error = left_f - warped
        g_mean, e_mean = mean(slope) / count, mean(error) / count
        cross = mean(slope * error) / count - g_mean * e_mean
        energy = mean(slope * slope) / count - g_mean * g_mean
        textured = valid & (energy > 1.0) & (x > 1.0)
        step = np.where(textured, -cross / np.maximum(energy, 1e-6), 0.0).astype(np.float32)
        refined = refined + np.clip(step, -max_step, max_step)
    keep = valid & (refined > 0)
    refined[~keep] = 0.0
    return refined, keep


@dataclass(frozen=True, eq=False)
class PreparedDisparity:
    """``ClassicalFrontend.prepare``'s result: the disparity of one stereo pair, computed ahead of time."""

    left: np.ndarray  # the arrays it was computed from (predict uses it for these very arrays only)
    right: np.ndarray
    grey_left: np.ndarray
    disparity: np.ndarray
    valid: np.ndarray
    prepare_ms: float
