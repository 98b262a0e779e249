"""A rotation-only guess of a pair's motion: the yaw whose rotation homography best maps the next image onto this
one, searched over a grid on small, blurred copies of both images.

The fallback of the sparse guide (``ClassicalFrontend.sparse_motion``) when KLT tracks nothing: in a sharp turn
the rotation moves every pixel by more than KLT's pyramid reaches, but a rotation's flow does not depend on depth,
so the images themselves say which yaw it was. Forward motion's parallax only blurs the minimum, which is why the
result is a guide (KLT's initial positions, DIS's pre-warp), never the estimate.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera
from .so3 import so3_exp


@dataclass(frozen=True)
class YawSearchConfig:
    """Settings of :func:`search_yaw`: the grid (degrees), the width the images are searched at, and the least
    share of the image a hypothesis must keep in view to be scored."""

    max_yaw_deg: float = 20.0
    step_deg: float = 1.0
    width: int = 160
    min_overlap: float = 0.3


def rotation_homography(camera: Camera, rotation: np.ndarray) -> np.ndarray:
    """The homography taking a pixel of frame t to frame t+1 when the camera turns by ``rotation`` (the rotation of
    ``T(t->t+1)``, camera t+1's orientation in camera t's frame) and does not move: ``K R^T K^-1``."""
    return camera.K @ np.asarray(rotation, dtype=np.float64).T @ np.linalg.inv(camera.K)


def _small(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    small = cv2.resize(image, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    return cv2.GaussianBlur(small, (3, 3), 0)


def search_yaw(left: np.ndarray, following: np.ndarray, camera: Camera,
               config: YawSearchConfig | None = None) -> np.ndarray:
    """The rotation (3x3) about the camera's y axis under which ``following`` (grey, t+1) warped onto ``left``
    (grey, t) differs least from it (mean absolute difference over the pixels kept in view), on a grid refined by
    a parabola through the best three; the identity if no hypothesis keeps enough in view. Both images at the
    camera's size."""
    c = config or YawSearchConfig()
    width = min(c.width, camera.width)
    height = max(8, int(round(camera.height * width / camera.width)))
    small_camera = camera.scaled(width, height)
    source, target = _small(left, (width, height)), _small(following, (width, height))
    ones = np.ones_like(target)
    yaws = np.radians(np.arange(-c.max_yaw_deg, c.max_yaw_deg + 1e-9, c.step_deg))
    costs = np.full(len(yaws), np.inf)
    for k, yaw in enumerate(yaws):
        homography = rotation_homography(small_camera, so3_exp(np.array([0.0, yaw, 0.0])))
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP  # sample following at H x for each pixel x of left
        warped = cv2.warpPerspective(target, homography, (width, height), flags=flags)
        seen = cv2.warpPerspective(ones, homography, (width, height), flags=flags) > 0.999
        if seen.mean() >= c.min_overlap:
            costs[k] = float(np.abs(warped - source)[seen].mean())
    if not np.isfinite(costs).any():
        return np.eye(3)
    best = int(np.argmin(costs))
    yaw = yaws[best]
    if 0 < best < len(yaws) - 1 and np.isfinite(costs[best - 1:best + 2]).all():
        before, at, after = costs[best - 1:best + 2]
        curvature = before - 2.0 * at + after
        if curvature > 0:
            yaw += 0.5 * (before - after) / curvature * (yaws[1] - yaws[0])
    return so3_exp(np.array([0.0, yaw, 0.0]))


__all__ = ["YawSearchConfig", "rotation_homography", "search_yaw"]
