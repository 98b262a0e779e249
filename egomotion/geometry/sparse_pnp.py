"""Sparse stereo motion: GFTT corners with a valid disparity, pyramidal KLT into the next image with a
forward-backward check, ``cv2.solvePnPRansac`` on the 3-D/2-D matches and Levenberg-Marquardt on its inliers.

The textbook stereo VO step, shared by the OpenCV peer (``egomotion.baselines.opencv_vo``, where it is the whole
estimate) and the classical front end, where it guides the dense flow of a pair that has no previous motion to
be guided by (``ClassicalFrontend.sparse_motion``). Pixel lengths are given at KITTI's native width
(``REFERENCE_WIDTH``) and scaled with the image.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..camera import REFERENCE_WIDTH, Camera
from .rotation_search import rotation_homography


@dataclass
class SparsePnPConfig:
    """Settings of :func:`sparse_pnp_motion` (standard values, no per-clip tuning)."""

    max_corners: int = 2000
    corner_quality: float = 0.01
    corner_min_distance: float = 10.0
    klt_window: float = 21.0
    klt_levels: int = 3
    klt_fb_threshold: float = 1.0  # forward-backward KLT check (px at the reference width)
    pnp_iterations: int = 200
    pnp_threshold: float = 1.0  # RANSAC reprojection threshold (px at the reference width)
    pnp_confidence: float = 0.999
    refine: bool = True  # LM refinement on the RANSAC inliers
    min_inliers: int = 8
    seed: int = 0


@dataclass
class SparseMotion:
    """:func:`sparse_pnp_motion`'s result; ``pose`` is None (with a ``reason``) when there is no estimate."""

    pose: np.ndarray | None  # 4x4 T(t->t+1), pose of camera t+1 in camera t's frame
    reason: str | None
    inlier_rows: np.ndarray = field(default_factory=lambda: np.empty(0, int))  # pixels of the PnP inliers
    inlier_cols: np.ndarray = field(default_factory=lambda: np.empty(0, int))
    matches: int = 0  # 3-D/2-D matches PnP saw
    timings_ms: dict[str, float] = field(default_factory=dict)  # corners, klt, pnp


def sparse_pnp_motion(left: np.ndarray, following: np.ndarray, depth: np.ndarray, depth_valid: np.ndarray,
                      camera: Camera, config: SparsePnPConfig | None = None,
                      initial_rotation: np.ndarray | None = None) -> SparseMotion:
    """``T(t->t+1)`` from grey uint8 ``left`` (t) and ``following`` (t+1) and the metric ``depth`` at t (with
    ``depth_valid``), all at the camera's size. ``initial_rotation``: a guess of the motion's rotation (3x3, e.g.
    :func:`egomotion.geometry.rotation_search.search_yaw`); KLT then starts each corner where that rotation alone
    would take it, and measures only what it got wrong (a sharp turn moves corners beyond KLT's pyramid). Never
    raises on content: too few corners, tracks or inliers give a result without a pose and a reason."""
    c = config or SparsePnPConfig()
    scale = camera.width / REFERENCE_WIDTH
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    corners = cv2.goodFeaturesToTrack(
        left, maxCorners=c.max_corners, qualityLevel=c.corner_quality,
        minDistance=max(1.0, c.corner_min_distance * scale), mask=depth_valid.astype(np.uint8))
    timings["corners"] = (time.perf_counter() - t0) * 1e3
    if corners is None or len(corners) < c.min_inliers:
        return SparseMotion(None, "too few corners with valid disparity", timings_ms=timings)

    t0 = time.perf_counter()
    window = max(5, int(round(c.klt_window * scale)) | 1)
    lk = dict(winSize=(window, window), maxLevel=c.klt_levels,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    if initial_rotation is None:
        tracked, status, _ = cv2.calcOpticalFlowPyrLK(left, following, corners, None, **lk)
        back, status_back, _ = cv2.calcOpticalFlowPyrLK(following, left, tracked, None, **lk)
    else:  # both directions start from the rotation's guess (the backward one: at the corners themselves)
        start = cv2.perspectiveTransform(corners.astype(np.float32), rotation_homography(camera, initial_rotation))
        tracked, status, _ = cv2.calcOpticalFlowPyrLK(left, following, corners, start,
                                                      flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        back, status_back, _ = cv2.calcOpticalFlowPyrLK(following, left, tracked, corners.copy(),
                                                         flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    fb_error = np.linalg.norm((back - corners).reshape(-1, 2), axis=1)
    keep = (status.ravel() == 1) & (status_back.ravel() == 1) & (fb_error <= max(0.25, c.klt_fb_threshold * scale))
    p0, p1 = corners.reshape(-1, 2)[keep], tracked.reshape(-1, 2)[keep]
    inside = (p1[:, 0] >= 0) & (p1[:, 0] <= camera.width - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= camera.height - 1)
    p0, p1 = p0[inside], p1[inside]
    timings["klt"] = (time.perf_counter() - t0) * 1e3
    if len(p0) < c.min_inliers:
        return SparseMotion(None, f"only {len(p0)} corners tracked into the next frame", timings_ms=timings)

    t0 = time.perf_counter()
    cols = np.clip(np.round(p0[:, 0]).astype(int), 0, camera.width - 1)
    rows = np.clip(np.round(p0[:, 1]).astype(int), 0, camera.height - 1)
    z = depth[rows, cols].astype(np.float64)
    good = z > 0
    p0, p1, z, rows, cols = p0[good], p1[good], z[good], rows[good], cols[good]
    points = np.stack([(p0[:, 0] - camera.cx) / camera.fx * z, (p0[:, 1] - camera.cy) / camera.fy * z, z], axis=1)
    image_points = p1.astype(np.float64)
    cv2.setRNGSeed(c.seed)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        points, image_points, camera.K, None, iterationsCount=c.pnp_iterations,
        reprojectionError=max(0.25, c.pnp_threshold * scale), confidence=c.pnp_confidence,
        flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inliers is None or len(inliers) < c.min_inliers:
        timings["pnp"] = (time.perf_counter() - t0) * 1e3
        return SparseMotion(None, "PnP RANSAC found no consistent motion", matches=len(points), timings_ms=timings)
    inliers = inliers.ravel()
    if c.refine:
        rvec, tvec = cv2.solvePnPRefineLM(points[inliers], image_points[inliers], camera.K, None, rvec, tvec)
    timings["pnp"] = (time.perf_counter() - t0) * 1e3

    # PnP maps points of camera t into camera t+1 (X1 = R X0 + t); T(t->t+1) is its inverse.
    rotation_01 = cv2.Rodrigues(rvec)[0]
    pose = np.eye(4)
    pose[:3, :3] = rotation_01.T
    pose[:3, 3] = -rotation_01.T @ tvec.ravel()
    return SparseMotion(pose, None, rows[inliers], cols[inliers], len(points), timings)


__all__ = ["SparseMotion", "SparsePnPConfig", "sparse_pnp_motion"]
