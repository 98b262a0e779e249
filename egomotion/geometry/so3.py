"""Rotations: the SO(3) exponential and logarithm (Rodrigues), batched, float64, numpy."""
from __future__ import annotations

import math

import numpy as np


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices ``[w]x`` (..., 3, 3) of vectors (..., 3): ``hat(a) @ b == a x b``."""
    w = np.asarray(w, dtype=np.float64)
    out = np.zeros((*w.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from axis-angle vectors (..., 3) (radians).

    Uses the Taylor series below 1e-4 rad so tiny rotations (the usual per-frame case) stay exact.
    """
    w = np.asarray(w, dtype=np.float64)
    if w.shape == (3,):  # one vector (every LM step): scalar math, a tenth of the batched form's overhead
        return _so3_exp_one(w)
    theta2 = (w * w).sum(axis=-1)[..., None, None]
    small = theta2 < 1e-8
    safe2 = np.where(small, 1.0, theta2)
    theta = np.sqrt(safe2)
    a = np.where(small, 1 - theta2 / 6, np.sin(theta) / theta)
    b = np.where(small, 0.5 - theta2 / 24, (1 - np.cos(theta)) / safe2)
    K = hat(w)
    return np.eye(3) + a * K + b * (K @ K)


def _so3_exp_one(w: np.ndarray) -> np.ndarray:
    theta2 = float(w @ w)
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta2 < 1e-8:
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        theta = math.sqrt(theta2)
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (..., 3) of rotation matrices (..., 3, 3), angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos = np.clip((trace - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    vee = np.stack((R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), axis=-1)
    sin = np.sin(theta)
    small = theta < 1e-4
    near_pi = theta > math.pi - 1e-3
    scale = np.where(small, 0.5 + theta * theta / 12, theta / (2 * np.where(small | near_pi, 1.0, sin)))
    out = vee * scale[..., None]
    if near_pi.any():
        # Near pi the antisymmetric part vanishes: take the axis from the symmetric part instead.
        sym = (R + np.swapaxes(R, -1, -2)) / 2 - cos[..., None, None] * np.eye(3)
        col = np.argmax(np.diagonal(sym, axis1=-2, axis2=-1), axis=-1)
        axis = np.take_along_axis(sym, col[..., None, None].repeat(3, axis=-2), axis=-1)[..., 0]
        axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
        sign = np.where((axis * vee).sum(-1, keepdims=True) < 0, -1.0, 1.0)
        out = np.where(near_pi[..., None], axis * sign * theta[..., None], out)
    return out
