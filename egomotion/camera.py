"""Pinhole stereo camera: intrinsics, baseline, and their rescaling with the image."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np


# KITTI odometry's native image width: size-dependent pixel settings (front end, sparse PnP) are given at it
# and scaled with the processing width
REFERENCE_WIDTH = 1241


class CalibrationError(ValueError):
    """A calibration file is missing, malformed, or lacks a needed projection matrix."""


@dataclass(frozen=True)
class Camera:
    """A rectified stereo camera.

    ``fx, fy, cx, cy`` are in pixels of an image ``width`` x ``height``; ``baseline`` is the
    distance from the left to the right camera in metres (positive, right camera at +x).
    Disparity follows KITTI: ``left[y, x] <-> right[y, x - d]``, depth ``Z = fx * baseline / d``.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "baseline"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise CalibrationError(f"camera {name} must be a positive finite number, got {value!r}")
        for name in ("cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise CalibrationError(f"camera {name} must be finite, got {getattr(self, name)!r}")
        if self.width <= 0 or self.height <= 0:
            raise CalibrationError(f"camera size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return (self.width, self.height)

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera for an image resized to ``width`` x ``height``.

        Pixel-corner convention: a resize by ``s`` maps pixel centre ``u`` to ``(u + 0.5) * s - 0.5``,
        which is what ``cv2.resize`` / bilinear ``align_corners=False`` do.
        """
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        return Camera(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            baseline=self.baseline,
            width=int(width),
            height=int(height),
        )

    def depth_from_disparity(self, disparity: np.ndarray) -> np.ndarray:
        """Depth in metres, 0 where the disparity is not positive (invalid)."""
        disparity = np.asarray(disparity, dtype=np.float32)
        depth = np.zeros_like(disparity)
        valid = disparity > 0
        depth[valid] = (self.fx * self.baseline) / disparity[valid]
        return depth

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Camera":
        return cls(**{k: data[k] for k in ("fx", "fy", "cx", "cy", "baseline", "width", "height")})

    @classmethod
    def from_kitti_calib(
        cls, path: str | Path, width: int, height: int, left: str = "P0", right: str = "P1"
    ) -> "Camera":
        """Read a KITTI ``calib.txt``; ``left``/``right`` name the projection rows (P0/P1 grey, P2/P3 colour)."""
        rows = read_kitti_calib(path)
        for key in (left, right):
            if key not in rows:
                raise CalibrationError(f"{path}: no '{key}:' row (found {sorted(rows) or 'none'})")
        P_left, P_right = rows[left], rows[right]
        fx, fy, cx, cy = P_left[0, 0], P_left[1, 1], P_left[0, 2], P_left[1, 2]
        # P[0,3] = -fx * (camera x offset); the baseline is the offset of right relative to left.
        baseline = -(P_right[0, 3] - P_left[0, 3]) / fx
        if baseline <= 0:
            raise CalibrationError(
                f"{path}: {right} is not to the right of {left} (baseline {baseline:.4f} m); check the camera order"
            )
        return cls(fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy), baseline=float(baseline),
                   width=int(width), height=int(height))


def read_kitti_calib(path: str | Path) -> dict[str, np.ndarray]:
    """Parse ``KEY: 12 numbers`` rows of a KITTI calibration file into 3x4 matrices."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"calibration file not found: {path}")
    rows: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or ":" not in line:
            continue
        key, _, values = line.partition(":")
        try:
            numbers = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError as exc:
            raise CalibrationError(f"{path}:{lineno}: '{key.strip()}' has a non-numeric value ({exc})") from None
        if numbers.size == 12:
            rows[key.strip()] = numbers.reshape(3, 4)
    return rows
