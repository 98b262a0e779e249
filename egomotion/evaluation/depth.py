"""Depth and disparity metrics: the Eigen-split depth protocol and KITTI 2015's D1.

Depth (Eigen et al. 2014, as evaluated by Garg et al. 2016 / Godard et al. 2017):

- evaluated pixels: ground truth with ``min_depth < gt < max_depth`` (the cap: 50 m or 80 m),
  inside the Garg crop (rows ``0.40810811 H .. 0.99189189 H``, cols ``0.03594771 W .. 0.96405229 W``,
  truncated to whole pixels as monodepth does) unless ``crop=None``;
- predictions are clipped to ``[min_depth, max_depth]``;
- abs rel ``mean(|p - g| / g)``, sq rel ``mean((p - g)^2 / g)``, RMSE ``sqrt(mean((p - g)^2))``,
  RMSE log ``sqrt(mean((ln p - ln g)^2))``, ``delta < 1.25^k``: fraction with ``max(p/g, g/p) < 1.25^k``;
- stereo-trained models are metric: no median scaling (``median_scaling=True`` exists for monocular
  baselines only);
- over a dataset: the mean of the per-image metrics.

Disparity (KITTI 2015 ``evaluate_scene_flow.cpp``): EPE ``mean |d_pred - d_gt|`` and D1, the
percentage of pixels with error > 3 px and > 5 % of the ground truth, pooled over all pixels.

As for flow, an optional ``mask`` (RANSAC inliers) restricts every metric; all ones = the full metric.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable

import cv2
import numpy as np

GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)  # (top, bottom, left, right) fractions
MIN_DEPTH_M = 1e-3
DEPTH_CAPS_M = (50.0, 80.0)
D1_ABS_THRESHOLD_PX = 3.0
D1_REL_THRESHOLD = 0.05

# Focal length (px) of KITTI's colour cameras by image width, as monodepth evaluates KITTI 2015 when
# no calibration file is at hand; the baseline is 0.54 m.
KITTI_WIDTH_TO_FOCAL = {1242: 721.5377, 1241: 718.856, 1224: 707.0493, 1238: 718.3351, 1226: 707.0912}
KITTI_BASELINE_M = 0.54

DEPTH_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def garg_crop_mask(height: int, width: int) -> np.ndarray:
    """The Garg crop as an HxW bool mask."""
    top, bottom, left, right = (np.array(GARG_CROP) * [height, height, width, width]).astype(np.int32)
    mask = np.zeros((height, width), dtype=bool)
    mask[top:bottom, left:right] = True
    return mask


@dataclass(frozen=True)
class DepthErrors:
    """Depth metrics over one image (or averaged over images)."""

    abs_rel: float | None
    sq_rel: float | None
    rmse: float | None
    rmse_log: float | None
    a1: float | None  # delta < 1.25
    a2: float | None  # delta < 1.25^2
    a3: float | None  # delta < 1.25^3
    pixels: int
    images: int = 1

    def to_dict(self) -> dict:
        return asdict(self)


def _as_map(name: str, value: np.ndarray, shape: tuple[int, ...] | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be HxW, got shape {arr.shape}")
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name} shape {arr.shape} differs from the ground truth's {shape}")
    return arr


def depth_selection(gt: np.ndarray, min_depth: float = MIN_DEPTH_M, max_depth: float = 80.0,
                    crop: str | None = "garg", mask: np.ndarray | None = None) -> np.ndarray:
    """The pixels the depth metrics use: GT inside (min_depth, max_depth), the crop, and ``mask``."""
    gt = _as_map("ground-truth depth", gt)
    with np.errstate(invalid="ignore"):
        sel = np.isfinite(gt) & (gt > min_depth) & (gt < max_depth)
    if crop == "garg":
        sel &= garg_crop_mask(*gt.shape)
    elif crop is not None:
        raise ValueError(f"crop must be 'garg' or None, got {crop!r}")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != gt.shape:
            raise ValueError(f"mask shape {mask.shape} differs from the ground truth's {gt.shape}")
        sel &= mask
    return sel


def depth_errors(pred: np.ndarray, gt: np.ndarray, min_depth: float = MIN_DEPTH_M, max_depth: float = 80.0,
                 crop: str | None = "garg", mask: np.ndarray | None = None,
                 median_scaling: bool = False) -> DepthErrors:
    """The seven Eigen metrics of ``pred`` against ``gt`` (HxW metres; gt <= 0 or non-finite = no GT)."""
    gt = _as_map("ground-truth depth", gt)
    pred = _as_map("predicted depth", pred, gt.shape)
    sel = depth_selection(gt, min_depth, max_depth, crop, mask)
    if not sel.any():
        return DepthErrors(None, None, None, None, None, None, None, 0)
    g, p = gt[sel], pred[sel]
    if not np.all(np.isfinite(p)):
        raise ValueError("predicted depth has NaN or inf at evaluated pixels")
    if median_scaling:
        p = p * (np.median(g) / np.median(p))
    p = np.clip(p, min_depth, max_depth)
    ratio = np.maximum(g / p, p / g)
    diff = p - g
    return DepthErrors(
        abs_rel=float(np.mean(np.abs(diff) / g)), sq_rel=float(np.mean(diff**2 / g)),
        rmse=float(np.sqrt(np.mean(diff**2))), rmse_log=float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2))),
        a1=float(np.mean(ratio < 1.25)), a2=float(np.mean(ratio < 1.25**2)), a3=float(np.mean(ratio < 1.25**3)),
        pixels=int(sel.sum()),
    )


def mean_depth_errors(per_image: Iterable[DepthErrors]) -> DepthErrors:
    """Mean of per-image metrics (the Eigen convention); images without evaluated pixels are skipped."""
    items = [e for e in per_image if e.pixels > 0]
    if not items:
        return DepthErrors(None, None, None, None, None, None, None, 0, images=0)
    values = {k: float(np.mean([getattr(e, k) for e in items])) for k in DEPTH_METRICS}
    return DepthErrors(**values, pixels=sum(e.pixels for e in items), images=len(items))


@dataclass(frozen=True)
class DisparityErrors:
    """Disparity errors over one set of pixels: EPE (px) and D1 (%)."""

    epe: float | None
    d1_percent: float | None
    pixels: int
    error_sum: float
    outliers: int

    def to_dict(self) -> dict:
        return asdict(self)


def disparity_errors(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None,
                     mask: np.ndarray | None = None) -> DisparityErrors:
    """EPE and D1 of ``pred`` against ``gt`` (HxW px) over ``valid`` (default: finite gt > 0) and ``mask``."""
    gt = _as_map("ground-truth disparity", gt)
    pred = _as_map("predicted disparity", pred, gt.shape)
    with np.errstate(invalid="ignore"):
        sel = np.isfinite(gt) & (gt > 0)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != gt.shape:
            raise ValueError(f"valid mask shape {valid.shape} differs from the ground truth's {gt.shape}")
        sel &= valid
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != gt.shape:
            raise ValueError(f"mask shape {mask.shape} differs from the ground truth's {gt.shape}")
        sel &= mask
    count = int(sel.sum())
    if count == 0:
        return DisparityErrors(None, None, 0, 0.0, 0)
    if not np.all(np.isfinite(pred[sel])):
        raise ValueError("predicted disparity has NaN or inf at evaluated pixels")
    err = np.abs(pred[sel] - gt[sel])
    outliers = int(((err > D1_ABS_THRESHOLD_PX) & (err > D1_REL_THRESHOLD * gt[sel])).sum())
    return DisparityErrors(float(err.mean()), 100.0 * outliers / count, count, float(err.sum()), outliers)


def pool_disparity_errors(per_image: Iterable[DisparityErrors]) -> DisparityErrors:
    """Pixel-pooled EPE and D1 over images (the devkit's way)."""
    items = [e for e in per_image if e.pixels > 0]
    pixels = sum(e.pixels for e in items)
    if pixels == 0:
        return DisparityErrors(None, None, 0, 0.0, 0)
    total, outliers = sum(e.error_sum for e in items), sum(e.outliers for e in items)
    return DisparityErrors(total / pixels, 100.0 * outliers / pixels, pixels, total, outliers)


def disparity_to_depth(disparity: np.ndarray, focal: float, baseline: float, doffs: float = 0.0) -> np.ndarray:
    """Depth ``Z = focal * baseline / (d + doffs)`` in metres; 0 (no depth) where ``d <= 0`` or not finite.

    ``doffs`` is the principal-point offset ``cx_right - cx_left`` (Middlebury); 0 for KITTI. A disparity
    of 0 means "no value" in every format here, so it stays invalid even when ``d + doffs > 0``.
    """
    d = np.asarray(disparity, dtype=np.float64)
    depth = np.zeros(d.shape, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0) & (d + doffs > 0)
    depth[ok] = focal * baseline / (d[ok] + doffs)
    return depth


def kitti_focal_for_width(width: int) -> float:
    """monodepth's KITTI focal length for an image ``width`` (ValueError for an unknown width)."""
    if width not in KITTI_WIDTH_TO_FOCAL:
        raise ValueError(f"no KITTI focal length known for width {width} (known: {sorted(KITTI_WIDTH_TO_FOCAL)}); "
                         f"give the focal length and baseline explicitly")
    return KITTI_WIDTH_TO_FOCAL[width]


def resize_disparity(disparity: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bilinear resize of a disparity map, scaling the values by the width factor."""
    disparity = np.asarray(disparity, dtype=np.float32)
    h, w = disparity.shape
    if (w, h) == (width, height):
        return disparity.copy()
    return cv2.resize(disparity, (width, height), interpolation=cv2.INTER_LINEAR) * (width / w)
