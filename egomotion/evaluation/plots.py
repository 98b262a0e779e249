"""Pictures for a sequence run: the top-down trajectory and inlier-mask overlays.

Both are drawn with numpy and OpenCV (no plotting library, no global state), so the batch service and
workers can draw from any thread.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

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
    with start / end markers, a legend, a grid and equal axes. Writes a 640x640 PNG; returns its path."""
    import cv2

    est_xyz = _positions(est, "est")
    gt_xyz = None if gt is None else _positions(gt, "gt")
    tracks = [est_xyz] if gt_xyz is None else [gt_xyz, est_xyz]
    canvas = np.full((TRAJECTORY_PX, TRAJECTORY_PX, 3), 255, dtype=np.uint8)
    frame = _PlotFrame.around(np.concatenate([t[:, [0, 2]] for t in tracks]))
    frame.draw_axes(canvas, title)
    if gt_xyz is not None:
        cv2.polylines(canvas, [frame.pixels(gt_xyz)], False, _BLACK, 2, cv2.LINE_AA, _SHIFT)
    cv2.polylines(canvas, [frame.pixels(est_xyz)], False, _BLUE, 2, cv2.LINE_AA, _SHIFT)
    start, end = frame.pixels(est_xyz[:1])[0], frame.pixels(est_xyz[-1:])[0]
    cv2.circle(canvas, tuple(int(v) for v in start), 6 << _SHIFT, _GREEN, -1, cv2.LINE_AA, _SHIFT)
    _square(canvas, end, 6, _RED, -1)
    legend = [("ground truth", _BLACK, "line")] if gt_xyz is not None else []
    legend += [("estimate", _BLUE, "line"), ("start", _GREEN, "dot"), ("end (estimate)", _RED, "square")]
    if gt_xyz is not None:
        _square(canvas, frame.pixels(gt_xyz[-1:])[0], 7, _BLACK, 1)
        legend.append(("end (ground truth)", _BLACK, "open square"))
    _draw_legend(canvas, legend, np.concatenate([frame.pixels(t) >> _SHIFT for t in tracks]))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), canvas[:, :, ::-1]):  # the canvas is RGB, OpenCV writes BGR
        raise OSError(f"could not write {path}")
    return path


# OpenCV rather than matplotlib: importing matplotlib and drawing one figure took about a second, longer than
# a short run itself; this picture is a few lines, a grid and a legend.
TRAJECTORY_PX = 640
_SHIFT = 4  # sub-pixel bits of cv2's drawing coordinates: smooth lines at any scale
_BLACK, _BLUE, _GREEN, _RED, _GRID = (0, 0, 0), (31, 119, 180), (44, 160, 44), (214, 39, 40), (225, 225, 225)
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX
_MARGIN = (70, 20, 40, 55)  # left, right, top, bottom: room for tick labels, the axis labels and the title


class _PlotFrame:
    """Data (x, z) metres -> canvas pixels, one scale for both axes (equal aspect), z up."""

    def __init__(self, x0: float, z0: float, metres_per_px: float) -> None:
        self.x0, self.z0, self.scale = x0, z0, metres_per_px

    @classmethod
    def around(cls, xz: np.ndarray) -> "_PlotFrame":
        left, right, top, bottom = _MARGIN
        width, height = TRAJECTORY_PX - left - right, TRAJECTORY_PX - top - bottom
        low, high = xz.min(axis=0), xz.max(axis=0)
        centre, span = (low + high) / 2, np.maximum(high - low, 1.0) * 1.08  # 4 % padding each side, >= 1 m
        scale = max(span[0] / width, span[1] / height)
        return cls(centre[0] - scale * (width / 2 + left), centre[1] - scale * (height / 2 + bottom), scale)

    def pixels(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 2) int32 canvas coordinates with _SHIFT fractional bits of the positions (N, 3)."""
        u = (xyz[:, 0] - self.x0) / self.scale
        v = TRAJECTORY_PX - (xyz[:, 2] - self.z0) / self.scale
        return np.rint(np.stack((u, v), axis=1) * (1 << _SHIFT)).astype(np.int32)

    def draw_axes(self, canvas: np.ndarray, title: str) -> None:
        import cv2

        left, right, top, bottom = _MARGIN
        x_low, x_high = self.x0 + self.scale * left, self.x0 + self.scale * (TRAJECTORY_PX - right)
        z_low, z_high = self.z0 + self.scale * bottom, self.z0 + self.scale * (TRAJECTORY_PX - top)
        step = _tick_step(max(x_high - x_low, z_high - z_low))
        for value in np.arange(np.ceil(x_low / step) * step, x_high, step):
            u = int(round((value - self.x0) / self.scale))
            cv2.line(canvas, (u, top), (u, TRAJECTORY_PX - bottom), _GRID, 1)
            _text(canvas, f"{_tick_label(value, step)}", (u, TRAJECTORY_PX - bottom + 16), centred=True)
        for value in np.arange(np.ceil(z_low / step) * step, z_high, step):
            v = int(round(TRAJECTORY_PX - (value - self.z0) / self.scale))
            cv2.line(canvas, (left, v), (TRAJECTORY_PX - right, v), _GRID, 1)
            _text(canvas, f"{_tick_label(value, step)}", (left - 6, v + 4), right_aligned=True)
        cv2.rectangle(canvas, (left, top), (TRAJECTORY_PX - right, TRAJECTORY_PX - bottom), _BLACK, 1)
        _text(canvas, "x (m)", ((left + TRAJECTORY_PX - right) // 2, TRAJECTORY_PX - 12), centred=True)
        _text(canvas, "z (m)", (8, top - 10))
        if title:
            _text(canvas, title, (TRAJECTORY_PX // 2, 22), scale=0.6, centred=True)


def _tick_step(span: float) -> float:
    """A 1-2-5 step giving about 6 grid lines over ``span``."""
    raw = span / 6
    power = 10.0 ** np.floor(np.log10(raw))
    return float(next(m * power for m in (1, 2, 5, 10) if m * power >= raw))


def _tick_label(value: float, step: float) -> str:
    return f"{round(value / step) * step + 0.0:g}"  # + 0.0: no "-0"


def _text(canvas: np.ndarray, text: str, at: tuple[int, int], scale: float = 0.42, centred: bool = False,
          right_aligned: bool = False) -> None:
    import cv2

    (width, _), _ = cv2.getTextSize(text, _FONT, scale, 1)
    u = at[0] - width // 2 if centred else at[0] - width if right_aligned else at[0]
    cv2.putText(canvas, text, (u, at[1]), _FONT, scale, _BLACK, 1, cv2.LINE_AA)


def _square(canvas: np.ndarray, centre: np.ndarray, half: int, colour: tuple, thickness: int) -> None:
    import cv2

    c = centre >> _SHIFT
    cv2.rectangle(canvas, (int(c[0]) - half, int(c[1]) - half), (int(c[0]) + half, int(c[1]) + half), colour,
                  thickness, cv2.LINE_AA)


def _draw_legend(canvas: np.ndarray, entries: list[tuple[str, tuple, str]], track_px: np.ndarray) -> None:
    """A boxed legend in the corner of the plot area that hides the fewest track points (``track_px`` (N, 2))."""
    import cv2

    left, right, top, bottom = _MARGIN
    row, width = 18, 170
    height = row * len(entries) + 6
    corners = [(TRAJECTORY_PX - right - 8 - width, top + 8), (left + 8, top + 8),
               (TRAJECTORY_PX - right - 8 - width, TRAJECTORY_PX - bottom - 8 - height),
               (left + 8, TRAJECTORY_PX - bottom - 8 - height)]

    def hidden(corner: tuple[int, int]) -> int:
        inside = ((track_px[:, 0] >= corner[0] - 4) & (track_px[:, 0] <= corner[0] + width + 4)
                  & (track_px[:, 1] >= corner[1] - 4) & (track_px[:, 1] <= corner[1] + height + 4))
        return int(inside.sum())

    x0, y0 = min(corners, key=hidden)  # ties: the first, top-right as matplotlib's "best" often is
    x1 = x0 + width
    cv2.rectangle(canvas, (x0, y0), (x1, y0 + row * len(entries) + 6), (255, 255, 255), -1)
    cv2.rectangle(canvas, (x0, y0), (x1, y0 + row * len(entries) + 6), (190, 190, 190), 1)
    for i, (label, colour, kind) in enumerate(entries):
        y = y0 + 14 + i * row
        if kind == "line":
            cv2.line(canvas, (x0 + 8, y - 4), (x0 + 34, y - 4), colour, 2, cv2.LINE_AA)
        elif kind == "dot":
            cv2.circle(canvas, (x0 + 21, y - 4), 5, colour, -1, cv2.LINE_AA)
        else:
            cv2.rectangle(canvas, (x0 + 16, y - 9), (x0 + 26, y + 1), colour, -1 if kind == "square" else 1)
        _text(canvas, label, (x0 + 42, y))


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
