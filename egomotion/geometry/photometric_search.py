"""A guess of a pair's motion from the images themselves: the forward motion (with a given rotation) under which
the next image, warped by the pair's stereo depth, agrees with this one on the most pixels.

The last resort of the sparse guide (``ClassicalFrontend.sparse_motion``) when KLT + PnP find no pose. Unguided, a
lead vehicle at the rig's speed (its image hardly moves, its flow is easy) outweighs a world whose flow DIS loses
at 2-3 m a pair, and RANSAC takes the vehicle's standstill for the rig's. Brightness does not have that bias: under
the wrong motion the world's pixels, most of the image, disagree; under the right one only the vehicle's do. A
road vehicle's motion between frames is mostly forward translation and yaw, so the search is a grid over the
forward translation for each candidate rotation (and any whole poses offered, such as the previous pair's motion),
then a finer grid around the best. The result is a guide (DIS's pre-warp), never the estimate.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from ..camera import Camera


@dataclass(frozen=True)
class ForwardSearchConfig:
    """Settings of :func:`search_forward_motion`: the forward translation's range and grids (metres a pair), the
    pixels scored, when a pixel agrees, and when a search has found anything."""

    max_forward_m: float = 6.0  # either way: a car reversing too; beyond this a pair is no road vehicle's
    coarse_step_m: float = 0.25
    fine_step_m: float = 0.05
    points: int = 4000  # textured pixels with depth scored, evenly spread over those there are
    agreement_grey: float = 12.0  # a pixel agrees when its brightness is within this of its warped match
    min_in_view: float = 0.3  # a candidate that moves more of the scored pixels out of view is not scored
    min_agreement: float = 0.2  # below this share nothing agrees enough to guide by


@dataclass(frozen=True)
class ForwardSearchResult:
    """The best pose (4x4 ``T(t->t+1)``, or None where no candidate reached ``min_agreement``) and its share of
    agreeing pixels among those kept in view; ``extra_agreements``: each extra pose's share as given (NaN for one
    that kept too few in view), where the candidates were scored."""

    pose: np.ndarray | None
    agreement: float
    extra_agreements: tuple[float, ...] = ()


def _scored_pixels(grey: np.ndarray, disparity: np.ndarray, valid: np.ndarray,
                   count: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of up to ``count`` pixels with depth and texture (gradient above the median of those with
    depth): a flat pixel agrees with any motion and tells none apart."""
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    gradient = np.hypot(gx, gy)
    with_depth = valid & (disparity > 0)
    if not with_depth.any():
        return np.empty(0, int), np.empty(0, int)
    textured = with_depth & (gradient > max(8.0, float(np.median(gradient[with_depth]))))
    rows, cols = np.nonzero(textured)
    if len(rows) > count:
        keep = np.linspace(0, len(rows) - 1, count).round().astype(int)
        rows, cols = rows[keep], cols[keep]
    return rows, cols


def photometric_agreement(grey: np.ndarray, following: np.ndarray, disparity: np.ndarray, valid: np.ndarray,
                          camera: Camera, poses: np.ndarray, config: ForwardSearchConfig | None = None) -> np.ndarray:
    """For each of ``poses`` (N x 4 x 4, ``T(t->t+1)``), the share of the scored pixels of ``grey`` (t) whose
    brightness agrees with ``following`` (t+1) where the pose and the pixel's ``disparity`` reproject it (a common
    brightness offset removed), among those kept in view; NaN for a pose that keeps fewer than ``min_in_view`` in
    view. All maps at the camera's size."""
    c = config or ForwardSearchConfig()
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    rows, cols = _scored_pixels(grey, disparity, valid, c.points)
    scores = np.full(len(poses), np.nan)
    if len(rows) == 0:
        return scores
    depth = camera.fx * camera.baseline / disparity[rows, cols].astype(np.float64)
    points = np.stack([(cols - camera.cx) / camera.fx * depth, (rows - camera.cy) / camera.fy * depth, depth])
    rt = np.transpose(poses[:, :3, :3], (0, 2, 1))  # X' = R^T (X - t)
    moved = rt @ points[None] - rt @ poses[:, :3, 3:4]
    z = moved[:, 2]
    ahead = z > 0.1
    z = np.where(ahead, z, 1.0)
    u = camera.fx * moved[:, 0] / z + camera.cx
    v = camera.fy * moved[:, 1] / z + camera.cy
    seen = ahead & (u >= 0) & (u <= camera.width - 1) & (v >= 0) & (v <= camera.height - 1)
    sampled = cv2.remap(following.astype(np.float32), u.astype(np.float32), v.astype(np.float32),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    difference = sampled - grey[rows, cols].astype(np.float32)[None]
    for k in range(len(poses)):
        kept = seen[k]
        if kept.mean() < c.min_in_view:
            continue
        offset = np.median(difference[k, kept])
        scores[k] = float(np.mean(np.abs(difference[k, kept] - offset) <= c.agreement_grey))
    return scores


def _forward_poses(rotation: np.ndarray, forwards: np.ndarray) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(forwards), 1, 1))
    poses[:, :3, :3] = rotation
    poses[:, 2, 3] = forwards
    return poses


def search_forward_motion(grey: np.ndarray, following: np.ndarray, disparity: np.ndarray, valid: np.ndarray,
                          camera: Camera, rotations: Sequence[np.ndarray], extra_poses: Sequence[np.ndarray] = (),
                          config: ForwardSearchConfig | None = None) -> ForwardSearchResult:
    """The pose under which ``following`` warped onto ``grey`` agrees best (:func:`photometric_agreement`): each of
    ``rotations`` (3x3) with a forward translation on the coarse grid, and each of ``extra_poses`` (4x4) as it is;
    then, from the best of those, the forward translation on the fine grid around it (its rotation and sideways
    translation kept). No pose where the best is at the grid's end (``max_forward_m`` either way: a motion beyond
    the range, or a rotation the candidates miss) or agrees on less than ``min_agreement``. Deterministic in its
    inputs."""
    c = config or ForwardSearchConfig()
    coarse = np.arange(-c.max_forward_m, c.max_forward_m + 1e-9, c.coarse_step_m)
    candidates = [_forward_poses(np.asarray(r, dtype=np.float64), coarse) for r in rotations]
    candidates += [np.asarray(p, dtype=np.float64)[None] for p in extra_poses]
    if not candidates:
        return ForwardSearchResult(None, 0.0)
    poses = np.concatenate(candidates)
    scores = photometric_agreement(grey, following, disparity, valid, camera, poses, c)
    extras = tuple(float(v) for v in scores[len(poses) - len(extra_poses):])
    if not np.isfinite(scores).any():
        return ForwardSearchResult(None, 0.0, extras)
    best_index = int(np.nanargmax(scores))
    best = poses[best_index]
    if best_index < len(poses) - len(extra_poses) and abs(best[2, 3]) >= c.max_forward_m - 1e-9:
        # best at the grid's end: the motion is beyond the range, or nothing in it explains the images
        return ForwardSearchResult(None, float(scores[best_index]), extras)
    fine = best[2, 3] + np.arange(-c.coarse_step_m, c.coarse_step_m + 1e-9, c.fine_step_m)
    fine = fine[np.abs(fine) <= c.max_forward_m + 1e-9]
    refined = np.tile(best, (len(fine), 1, 1))
    refined[:, 2, 3] = fine
    refined_scores = photometric_agreement(grey, following, disparity, valid, camera, refined, c)
    if not np.isfinite(refined_scores).any():
        return ForwardSearchResult(None, 0.0, extras)
    k = int(np.nanargmax(refined_scores))
    agreement = float(refined_scores[k])
    return ForwardSearchResult(refined[k] if agreement >= c.min_agreement else None, agreement, extras)


__all__ = ["ForwardSearchConfig", "ForwardSearchResult", "photometric_agreement", "search_forward_motion"]
