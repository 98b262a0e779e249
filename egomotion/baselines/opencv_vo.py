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
from ..frontends.classical import ClassicalConfig, ClassicalFrontend
from ..geometry.sparse_pnp import SparsePnPConfig, sparse_pnp_motion
from ..images import ImageError, normalize_image, resize, to_gray
from ..motion import Motion


@dataclass
class OpenCVVOConfig(SparsePnPConfig):
    """Settings of the peer VO: the sparse step's (corners, KLT, PnP; pixel lengths at ``REFERENCE_WIDTH``, 1241 px,
    scaled with the width), the processing size and the stereo matcher."""

    size: tuple[int, int] | None = PAPER_SIZE  # processing (width, height); None = native
    # the textbook matcher: SGBM on the full images at every size, its disparity as SGBM gives it (ours may halve
    # the images first and refines the sub-pixel disparity; the peer does neither)
    stereo: ClassicalConfig = field(default_factory=lambda: ClassicalConfig(disparity_max_width=None,
                                                                            disparity_refine_iterations=0))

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
    fork_safe = True  # plain OpenCV state: a forked process may go on using it (egomotion.odometry.processes)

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
    def solve(motion: Motion, following: object = None) -> Motion:
        """The step's motion as it is (``following``, ``Estimator.solve``'s t+1 frame, is not used: the peer fits no
        second disparity)."""
        return motion

    def step(self, left_t: np.ndarray, right_t: np.ndarray, left_t1: np.ndarray, camera: Camera) -> Motion:
        """Estimate ``T(t->t+1)`` (pose of camera t+1 in camera t's frame)."""
        c = self.config
        started = time.perf_counter()
        cam = self.processing_camera(camera)
        left, right, nxt = (self._prepare(img, name, camera) for img, name in
                            ((left_t, "left_t"), (right_t, "right_t"), (left_t1, "left_t1")))
        timings = {"preprocess": (time.perf_counter() - started) * 1e3}
        ident = {"frontend": self.name, "model_id": self.model_id}

        t0 = time.perf_counter()
        disparity, disparity_valid = self._stereo.disparity(left, right)
        depth = cam.depth_from_disparity(disparity)
        timings["disparity"] = (time.perf_counter() - t0) * 1e3

        sparse = sparse_pnp_motion(left, nxt, depth, disparity_valid, cam, c)
        timings.update(sparse.timings_ms)
        timings["total"] = (time.perf_counter() - started) * 1e3
        if sparse.pose is None:
            return Motion.no_estimate(sparse.reason, left.shape, depth, timings, **ident)
        pose = sparse.pose
        w = cv2.Rodrigues(pose[:3, :3])[0].ravel()
        mask = np.zeros(left.shape, dtype=bool)
        mask[sparse.inlier_rows, sparse.inlier_cols] = True
        return Motion(status="ok", pose=pose, v=pose[:3, 3].copy(), w=w, inlier_mask=mask, depth=depth,
                      inlier_ratio=len(sparse.inlier_rows) / max(sparse.matches, 1), timings_ms=timings, **ident)


__all__ = ["OpenCVStereoVO", "OpenCVVOConfig"]
