"""Dense optical flow predicted by a rigid camera motion and a disparity map (exact reprojection, numpy).

The classical front end pre-warps the next image by this flow before DIS (``ClassicalConfig`` docs): the
flow of a static scene is ``pi(R^T (X - t)) - x`` for ``X`` the back-projection of pixel ``x`` at depth
``Z = fx b / d``. With inverse depth ``q = d / (fx b)`` and the ray ``r = [xn, yn, 1]``,
``R^T (X - t) / Z = R^T r - q R^T t``: every pixel costs a few multiply-adds, and ``d = 0`` (no depth, the
sky) is a point at infinity, whose flow is the rotation's alone.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..camera import Camera


def rigid_flow(disparity: np.ndarray, camera: Camera, pose: np.ndarray) -> np.ndarray:
    """Flow t->t+1 (float32 HxWx2, pixels) of the static scene seen with ``disparity`` (float HxW, pixels; 0 =
    infinitely far) when the camera moves by ``pose`` = ``T(t->t+1)`` (4x4, camera t+1 in camera t's frame).

    A point that the motion puts behind camera t+1 (or onto its plane) gets a flow that leaves the image."""
    height, width = disparity.shape
    if (width, height) != camera.size:
        raise ValueError(f"disparity is {width}x{height} but the camera is {camera.width}x{camera.height}")
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise ValueError(f"pose must be a finite 4x4 matrix, got shape {pose.shape}")
    rt = pose[:3, :3].T  # X' = R^T (X - t)
    c = rt @ pose[:3, 3]
    xn = ((np.arange(width, dtype=np.float32) - camera.cx) / camera.fx)[None, :]
    yn = ((np.arange(height, dtype=np.float32) - camera.cy) / camera.fy)[:, None]
    q = disparity.astype(np.float32, copy=False) * np.float32(1.0 / (camera.fx * camera.baseline))
    f32 = np.float32

    def row(k: int) -> np.ndarray:  # (R^T r - q R^T t)_k, (H, W); the q-free part is a sum of a row and a column
        out = q * f32(-c[k])
        out += f32(rt[k, 0]) * xn + f32(rt[k, 2])
        out += f32(rt[k, 1]) * yn
        return out

    z = row(2)
    behind = z <= 1e-6
    z[behind] = 1e-6  # projects far outside the image: the warp then marks it invalid
    np.divide(f32(1.0), z, out=z)
    u, v = row(0), row(1)
    u *= z
    u -= xn
    u *= f32(camera.fx)
    v *= z
    v -= yn
    v *= f32(camera.fy)
    flow = cv2.merge((u, v))
    flow[behind] = np.float32(4.0 * max(width, height))
    return flow


__all__ = ["rigid_flow"]
