"""Pictures for a sequence run: the top-down trajectory and inlier-mask overlays.

Matplotlib is used through its object API on the Agg canvas (no pyplot state, no display), so
the batch service and workers can plot from any thread. Overlays are pure numpy + one PNG write.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

TRAJECTORY_SIZE_IN = (6.4, 6.4)
TRAJECTORY_DPI = 100  # 640 x 640 px
INLIER_RGB = (0, 200, 0)
OUTLIER_RGB = (230, 0, 0)


def _positions(poses, name: str) -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] not in ((4, 4), (3, 4)) or arr.shape[0] == 0:
        raise ValueError(f"{name}: expected poses of shape (N, 4, 4) or (N, 3, 4), got {arr.shape}")
    positions = arr[:, :3, 3]
    if not np.isfinite(positions).all():
        raise ValueError(f"{name}: poses have NaN or inf positions")
    return positions


def plot_trajectory(path: str | Path, est, gt=None, title: str = "") -> Path:
    """Top-down view (x right, z forward, metres) of the estimate and, if given, the ground truth,
    with start / end markers, a legend and equal axes. Writes a 640x640 PNG; returns its path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    est_xyz = _positions(est, "est")
    gt_xyz = None if gt is None else _positions(gt, "gt")
    fig = Figure(figsize=TRAJECTORY_SIZE_IN, dpi=TRAJECTORY_DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if gt_xyz is not None:
        ax.plot(gt_xyz[:, 0], gt_xyz[:, 2], color="black", linewidth=1.5, label="ground truth")
    ax.plot(est_xyz[:, 0], est_xyz[:, 2], color="tab:blue", linewidth=1.5, label="estimate")
    ax.plot(est_xyz[0, 0], est_xyz[0, 2], "o", color="tab:green", markersize=7, label="start", linestyle="none")
    ax.plot(est_xyz[-1, 0], est_xyz[-1, 2], "s", color="tab:red", markersize=7, label="end (estimate)",
            linestyle="none")
    if gt_xyz is not None:
        ax.plot(gt_xyz[-1, 0], gt_xyz[-1, 2], "s", markerfacecolor="none", markeredgecolor="black",
                markersize=8, label="end (ground truth)", linestyle="none")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")  # fixed figure size: the PNG is always 640 x 640
    return path


def _as_bool_mask(mask, name: str) -> np.ndarray:
    arr = np.asarray(mask)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"{name}: expected a 2-D mask, got shape {arr.shape}")
    if arr.dtype == bool:
        return arr
    if np.issubdtype(arr.dtype, np.integer) or (np.issubdtype(arr.dtype, np.floating) and np.isfinite(arr).all()):
        return arr != 0
    raise ValueError(f"{name}: mask must be boolean or 0/1 numbers (got {arr.dtype}, or NaN)")


def _resize_nearest(mask: np.ndarray, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour resize by pixel centres (an integer upscale repeats each pixel exactly)."""
    h, w = mask.shape
    if (h, w) == (height, width):
        return mask
    rows = np.minimum(((np.arange(height) + 0.5) * h / height).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * w / width).astype(np.int64), w - 1)
    return mask[rows[:, None], cols[None, :]]


def inlier_overlay(image, mask, valid=None, alpha: float = 0.45) -> np.ndarray:
    """Tint ``image`` (uint8 HxW or HxWx3) by the RANSAC verdict: inliers green, outliers red, pixels
    outside ``valid`` (no flow/disparity) left as they are. ``mask`` / ``valid`` (bool, any size,
    e.g. the processing resolution) are resized to the image by nearest neighbour. Returns RGB
    uint8 at the image's size; with ``valid=None`` every pixel counts as valid."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise ValueError(f"image must be HxW or HxWx3, got shape {img.shape}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    inliers = _as_bool_mask(mask, "mask")
    valid_mask = np.ones_like(inliers) if valid is None else _as_bool_mask(valid, "valid")
    if valid_mask.shape != inliers.shape:
        raise ValueError(f"valid mask {valid_mask.shape} and inlier mask {inliers.shape} differ in shape")
    # state per mask pixel: 0 plain, 1 inlier, 2 outlier; resized once, then one table look-up
    state = np.where(valid_mask, np.where(inliers, 1, 2), 0).astype(np.uint8)
    state = _resize_nearest(state, img.shape[0], img.shape[1])
    lut = _blend_table(alpha)
    if img.ndim == 2:
        return lut[state, img]
    return lut[state[:, :, None], img, np.arange(3)]


def _blend_table(alpha: float) -> np.ndarray:
    """``(3, 256, 3)`` uint8: output RGB for (state, input value, channel)."""
    values = np.arange(256, dtype=np.float64)[:, None]
    plain = np.repeat(values, 3, axis=1)
    tinted = [(1.0 - alpha) * values + alpha * np.asarray(colour, dtype=np.float64)[None, :]
              for colour in (INLIER_RGB, OUTLIER_RGB)]
    return np.clip(np.rint(np.stack([plain, *tinted])), 0, 255).astype(np.uint8)


def save_inlier_overlay(path: str | Path, image, mask, valid=None) -> Path:
    """Write :func:`inlier_overlay` as a PNG (lossless); returns the path."""
    import cv2

    overlay = inlier_overlay(image, mask, valid)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # compression level 1: lossless still, several times faster than the default 3 on photos
    if not cv2.imwrite(str(path), cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"could not write overlay PNG {path}")
    return path


DEPTH_VIEW_MAX_M = 50.0  # colour-mapped depth: 0 m (red) to this (blue); farther is drawn as this


def depth_colour_table() -> np.ndarray:
    """``(256, 3)`` uint8 RGB: the colour of depth ``k / 255 * DEPTH_VIEW_MAX_M`` (turbo, reversed: near is red)."""
    import cv2

    ramp = np.arange(255, -1, -1, dtype=np.uint8).reshape(256, 1)
    return cv2.cvtColor(cv2.applyColorMap(ramp, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB).reshape(256, 3)


def colour_depth(depth, max_m: float = DEPTH_VIEW_MAX_M) -> np.ndarray:
    """A depth map (metres HxW, 0 / NaN / inf = invalid) as RGB uint8 by :func:`depth_colour_table`,
    clipped at ``max_m``; invalid pixels black."""
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"depth: expected a 2-D map, got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    index = np.clip(np.rint(np.where(valid, d, 0.0) / max_m * 255.0), 0, 255).astype(np.uint8)
    rgb = depth_colour_table()[index]
    rgb[~valid] = 0
    return rgb
