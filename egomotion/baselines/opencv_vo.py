"""The textbook OpenCV stereo visual odometry: the peer our motion-field pipeline must beat.

Per frame pair: GFTT corners on left_t (where the disparity is valid), depth at the corners from the
same StereoSGBM disparity the classical front end computes, pyramidal KLT into left_t+1 with a
forward-backward check, ``cv2.solvePnPRansac`` on the 3-D/2-D matches, then Levenberg-Marquardt
refinement on the RANSAC inliers. A straightforward, honest implementation with standard settings
(no per-clip tuning); pixel quantities are given at KITTI's native width and scaled with the image.

``OpenCVStereoVO`` has the estimator's surface (``step``, ``measure`` / ``solve``, ``uses_right_image``,
``config.describe()``, ``frontend.name``), so ``egomotion.pipeline.run_sequence`` and the benchmark run it
exactly as they run ``Estimator``; its step is not split (``measure`` does it all), so a sequence run overlaps
only the image decoding with it.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from ..camera import Camera
from ..estimator import PAPER_SIZE
from ..frontends.classical import REFERENCE_WIDTH, ClassicalConfig, ClassicalFrontend
from ..images import ImageError, normalize_image, resize, to_gray
from ..motion import Motion


@dataclass
class OpenCVVOConfig:
    """Settings of the peer VO; pixel lengths at ``REFERENCE_WIDTH`` (1241 px), scaled with the width."""

    size: tuple[int, int] | None = PAPER_SIZE  # processing (width, height); None = native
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
    stereo: ClassicalConfig = field(default_factory=ClassicalConfig)

    def describe(self) -> dict:
        """A JSON-able summary, recorded with every result."""
        data = asdict(self)
        data["size"] = "native" if self.size is None else f"{self.size[0]}x{self.size[1]}"
        data["stereo"] = self.stereo.model_id()
        return data


class OpenCVStereoVO:
    """GFTT + SGBM depth + KLT + PnP-RANSAC stereo VO with the ``Estimator`` surface."""

    name = "opencv-vo"
    uses_right_image = True
    fork_safe = True  # plain OpenCV state: a forked process may go on using it (egomotion.parallel)

    def __init__(self, config: OpenCVVOConfig | None = None) -> None:
        self.config = config or OpenCVVOConfig()
        self._stereo = ClassicalFrontend(self.config.stereo)
        self.model_id = f"gftt-klt-pnp+{self._stereo.model_id}"

    @property
    def frontend(self) -> "OpenCVStereoVO":
        """The pipeline reports ``estimator.frontend.name``; the peer is its own front end."""
        return self

    def processing_camera(self, camera: Camera) -> Camera:
        return camera if self.config.size is None else camera.scaled(*self.config.size)

    def _prepare(self, image: np.ndarray, name: str, camera: Camera) -> np.ndarray:
        image = to_gray(normalize_image(image, name))
        if (image.shape[1], image.shape[0]) != camera.size:
            raise ImageError(f"{name}: size {image.shape[1]}x{image.shape[0]} does not match the camera's "
                             f"{camera.width}x{camera.height}")
        return image if self.config.size is None else resize(image, *self.config.size)

    def measure(self, left_t: np.ndarray, right_t: np.ndarray, left_t1: np.ndarray, camera: Camera) -> Motion:
        """The whole step (the peer has no separate geometry half); :meth:`solve` passes it on."""
        return self.step(left_t, right_t, left_t1, camera)

    @staticmethod
    def solve(motion: Motion) -> Motion:
        return motion

    def step(self, left_t: np.ndarray, right_t: np.ndarray, left_t1: np.ndarray, camera: Camera) -> Motion:
        """Estimate ``T(t->t+1)`` (pose of camera t+1 in camera t's frame)."""
        c = self.config
        started = time.perf_counter()
        cam = self.processing_camera(camera)
        left, right, nxt = (self._prepare(img, name, camera) for img, name in
                            ((left_t, "left_t"), (right_t, "right_t"), (left_t1, "left_t1")))
        scale = cam.width / REFERENCE_WIDTH
        timings = {"preprocess": (time.perf_counter() - started) * 1e3}
        ident = {"frontend": self.name, "model_id": self.model_id}

        t0 = time.perf_counter()
        disparity, disparity_valid = self._stereo.disparity(left, right)
        depth = cam.depth_from_disparity(disparity)
        timings["disparity"] = (time.perf_counter() - t0) * 1e3

        def give_up(reason: str) -> Motion:
            timings["total"] = (time.perf_counter() - started) * 1e3
            return Motion.no_estimate(reason, left.shape, depth, timings, **ident)

        t0 = time.perf_counter()
        corners = cv2.goodFeaturesToTrack(
            left, maxCorners=c.max_corners, qualityLevel=c.corner_quality,
            minDistance=max(1.0, c.corner_min_distance * scale), mask=disparity_valid.astype(np.uint8))
        timings["corners"] = (time.perf_counter() - t0) * 1e3
        if corners is None or len(corners) < c.min_inliers:
            return give_up("too few corners with valid disparity")

        t0 = time.perf_counter()
        window = max(5, int(round(c.klt_window * scale)) | 1)
        lk = dict(winSize=(window, window), maxLevel=c.klt_levels,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        tracked, status, _ = cv2.calcOpticalFlowPyrLK(left, nxt, corners, None, **lk)
        back, status_back, _ = cv2.calcOpticalFlowPyrLK(nxt, left, tracked, None, **lk)
        fb_error = np.linalg.norm((back - corners).reshape(-1, 2), axis=1)
        keep = (status.ravel() == 1) & (status_back.ravel() == 1) & (fb_error <= max(0.25, c.klt_fb_threshold * scale))
        p0, p1 = corners.reshape(-1, 2)[keep], tracked.reshape(-1, 2)[keep]
        inside = (p1[:, 0] >= 0) & (p1[:, 0] <= cam.width - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= cam.height - 1)
        p0, p1 = p0[inside], p1[inside]
        timings["klt"] = (time.perf_counter() - t0) * 1e3
        if len(p0) < c.min_inliers:
            return give_up(f"only {len(p0)} corners tracked into the next frame")

        t0 = time.perf_counter()
        cols = np.clip(np.round(p0[:, 0]).astype(int), 0, cam.width - 1)
        rows = np.clip(np.round(p0[:, 1]).astype(int), 0, cam.height - 1)
        z = depth[rows, cols].astype(np.float64)
        good = z > 0
        p0, p1, z, rows, cols = p0[good], p1[good], z[good], rows[good], cols[good]
        points = np.stack([(p0[:, 0] - cam.cx) / cam.fx * z, (p0[:, 1] - cam.cy) / cam.fy * z, z], axis=1)
        image_points = p1.astype(np.float64)
        cv2.setRNGSeed(c.seed)
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            points, image_points, cam.K, None, iterationsCount=c.pnp_iterations,
            reprojectionError=max(0.25, c.pnp_threshold * scale), confidence=c.pnp_confidence,
            flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or inliers is None or len(inliers) < c.min_inliers:
            timings["pnp"] = (time.perf_counter() - t0) * 1e3
            return give_up("PnP RANSAC found no consistent motion")
        inliers = inliers.ravel()
        if c.refine:
            rvec, tvec = cv2.solvePnPRefineLM(points[inliers], image_points[inliers], cam.K, None, rvec, tvec)
        timings["pnp"] = (time.perf_counter() - t0) * 1e3

        # PnP maps points of camera t into camera t+1 (X1 = R X0 + t); T(t->t+1) is its inverse.
        rotation_01 = cv2.Rodrigues(rvec)[0]
        pose = np.eye(4)
        pose[:3, :3] = rotation_01.T
        pose[:3, 3] = -rotation_01.T @ tvec.ravel()
        w = cv2.Rodrigues(pose[:3, :3])[0].ravel()
        mask = np.zeros(left.shape, dtype=bool)
        mask[rows[inliers], cols[inliers]] = True
        timings["total"] = (time.perf_counter() - started) * 1e3
        return Motion(status="ok", pose=pose, v=pose[:3, 3].copy(), w=w, inlier_mask=mask, depth=depth,
                      inlier_ratio=len(inliers) / max(len(points), 1), timings_ms=timings, **ident)


__all__ = ["OpenCVStereoVO", "OpenCVVOConfig"]
