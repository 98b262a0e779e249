"""The classical front end: OpenCV StereoSGBM disparity (:mod:`.stereo`) and DIS optical flow (:mod:`.dis_flow`),
with cheap consistency checks, guided by a motion prior or a sparse estimate (:mod:`.sparse_guide`).

It makes the pipeline useful before any network is trained and is the honest baseline the learned
front end must beat. Every size-dependent parameter is given at KITTI's native width
(``REFERENCE_WIDTH`` = 1241 px) and scaled with the processing width, so one configuration serves
448x128 (the paper's size) and native 1226x370 / 1241x376 alike (:mod:`.config`). See
``docs/classical-frontend.md`` for the reasoning behind each default.
"""
from __future__ import annotations

import time
from dataclasses import asdict
from typing import Callable

import numpy as np

from ...camera import Camera
from ...concurrency import concurrently
from ...geometry.rotation_search import search_yaw
from ...images import ImageError, normalize_image, to_gray
from ..base import FrontendOutput
from .config import ClassicalConfig
from .dis_flow import DisFlow
from .sizes import halved_size, inside_border
from .sparse_guide import sparse_motion
from .stereo import PreparedDisparity, SgbmDisparity


class ClassicalFrontend:
    """StereoSGBM left disparity + DIS flow t->t+1, implementing the ``Frontend`` protocol."""

    name = "classical"
    uses_right_image = True
    uses_motion_prior = True  # predict() takes motion_prior (the Estimator passes it when configured to)
    fork_safe = True  # plain OpenCV state: a forked process may go on using it (egomotion.odometry.processes)

    def __init__(self, config: ClassicalConfig | None = None, **overrides) -> None:
        base = config or ClassicalConfig()
        self.config = ClassicalConfig(**{**asdict(base), **overrides}) if overrides else base
        self.model_id = self.config.model_id()
        self.stereo = SgbmDisparity(self.config)
        self.dis = DisFlow(self.config)

    # -- the stages, at a given size (their own modules: stereo, dis_flow, sparse_guide) ----------
    def dis_finest_scale(self, width: int) -> int:
        """DIS's finest pyramid level at this width (:meth:`DisFlow.finest_scale`)."""
        return self.dis.finest_scale(width)

    def flow_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) DIS works at (:meth:`DisFlow.size`)."""
        return self.dis.size(width, height)

    def disparity_scale(self, width: int) -> int:
        """How many times SGBM's images are halved at this width (:meth:`SgbmDisparity.scale`)."""
        return self.stereo.scale(width)

    def map_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) of the maps :meth:`predict` returns for images this size: the image's, or with
        ``maps_at_working_size`` the larger of DIS's and SGBM's working sizes when both are halved."""
        if not self.config.maps_at_working_size:
            return width, height
        return halved_size(width, height, min(self.dis_finest_scale(width), self.disparity_scale(width)))

    def disparity(self, left: np.ndarray, right: np.ndarray,
                  size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Left disparity and its validity from grey uint8 images (:meth:`SgbmDisparity.disparity`)."""
        return self.stereo.disparity(left, right, size)

    def flow(self, left_t: np.ndarray, left_t1: np.ndarray, prior: np.ndarray | None = None,
             size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """DIS flow t->t+1 and its validity from grey uint8 images (:meth:`DisFlow.flow`)."""
        return self.dis.flow(left_t, left_t1, prior, size)

    def flow_region(self, height: int, width: int, guided: bool, keep_pyramid: bool = False) -> tuple[slice, slice]:
        """(rows, columns) that DIS sees (:meth:`DisFlow.region`)."""
        return self.dis.region(height, width, guided, keep_pyramid)

    def prior_flow(self, disparity: np.ndarray, valid: np.ndarray, camera: Camera, pose: np.ndarray) -> np.ndarray:
        """The flow ``pose`` gives the static scene at this disparity, as DIS's guess (:meth:`DisFlow.prior_flow`)."""
        return self.dis.prior_flow(disparity, valid, camera, pose)

    def sparse_motion(self, prepared: "PreparedDisparity", left_t1: np.ndarray, camera: Camera,
                      fallback: np.ndarray | None = None, corners_only: bool = False) -> np.ndarray | None:
        """``T(t->t+1)`` from sparse corners of the prepared frame tracked into ``left_t1``, else from a search of
        the motion the images agree with (:func:`egomotion.frontends.classical.sparse_guide.sparse_motion`;
        ``sparse_yaw_search``, ``sparse_photometric_search``), or None: the guide of a pair that has no previous
        motion (``Estimator``, ``EstimatorConfig.sparse_guided_restarts``). ``fallback``: the previous pair's
        motion at a chain's restart, scored beside the search's candidates (or, without the search, the caller's
        to use where the corners give no pose). ``corners_only``: whether the corners alone give a pose, the
        pair's own guide whatever came before it."""
        following = self._grey((left_t1,), ("left_t1",), camera)[0]
        return sparse_motion(prepared, following, camera, self.config.sparse_yaw_search,
                             self.config.sparse_photometric_search, fallback, corners_only,
                             self.config.sparse_photometric_check)

    # -- the unguided retry ----------------------------------------------------------------------
    def _retry_unguided(self, valid: np.ndarray) -> bool:
        """Whether an unguided flow (``valid``: its mask, border applied) kept so few pixels that DIS likely did not
        converge (``unguided_retry_valid``)."""
        fraction = self.config.unguided_retry_valid
        if fraction is None:
            return False
        inside = max(1, int(np.count_nonzero(self.border_mask(*valid.shape))))
        return int(np.count_nonzero(valid)) < fraction * inside

    def _rotation_guided_retry(self, left_t: np.ndarray, left_t1: np.ndarray, camera: Camera,
                               disparity: np.ndarray, disparity_valid: np.ndarray,
                               first: tuple[np.ndarray, np.ndarray],
                               timed_flow: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                               timings: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
        """The flow again, guided by a yaw search's rotation (a sharp turn's flow beyond DIS's reach unguided);
        whichever of it and ``first`` keeps more valid pixels. Timing ``unguided_retry`` (the flow's included)."""
        t0 = time.perf_counter()
        first_flow_ms = timings.get("flow", 0.0)
        pose = np.eye(4)
        pose[:3, :3] = search_yaw(left_t, left_t1, camera)
        again = timed_flow(self.prior_flow(disparity, disparity_valid, camera, pose))
        timings["flow"] = first_flow_ms + timings.get("flow", 0.0)
        timings["unguided_retry"] = (time.perf_counter() - t0) * 1e3
        return again if np.count_nonzero(again[1]) > np.count_nonzero(first[1]) else first

    def border_mask(self, height: int, width: int) -> np.ndarray:
        """True away from the image border (``border`` px at the reference width, scaled)."""
        return inside_border(height, width, self.config.border_px(width))

    def _grey(self, images: tuple[np.ndarray, ...], names: tuple[str, ...], camera: Camera) -> list[np.ndarray]:
        """Grey uint8 versions of ``images``, checked to share one size that matches ``camera``."""
        grey = [to_gray(normalize_image(image, name)) for image, name in zip(images, names)]
        if len({img.shape for img in grey}) != 1:
            sizes = ", ".join(f"{n} {img.shape[1]}x{img.shape[0]}" for n, img in zip(names, grey))
            raise ImageError(f"images differ in size: {sizes}")
        height, width = grey[0].shape
        if (width, height) != camera.size:
            raise ImageError(f"images are {width}x{height} but the camera is {camera.width}x{camera.height}")
        return grey

    def prepare(self, left_t: np.ndarray, right_t: np.ndarray, camera: Camera) -> PreparedDisparity:
        """The disparity of a stereo pair ahead of time, for ``predict(..., prepared=...)`` once the next
        left image exists (the SGBM half of the work; ``Estimator.prepare`` calls it between frames)."""
        started = time.perf_counter()
        grey_left, grey_right = self._grey((left_t, right_t), ("left_t", "right_t"), camera)
        disparity, valid = self.disparity(grey_left, grey_right, self.map_size(*camera.size))
        return PreparedDisparity(left_t, right_t, grey_left, disparity, valid, (time.perf_counter() - started) * 1e3)

    @staticmethod
    def prepared_disparity(prepared: PreparedDisparity) -> tuple[np.ndarray, np.ndarray]:
        """The disparity and validity of a :meth:`prepare`d frame, at the size of :meth:`predict`'s maps: a pair's
        t+1 disparity for the exact refinement's symmetric residual (``Estimator.solve``)."""
        return prepared.disparity, prepared.valid

    def predict(self, left_t: np.ndarray, right_t: np.ndarray, left_t1: np.ndarray,
                camera: Camera, prepared: PreparedDisparity | None = None,
                motion_prior: np.ndarray | None = None) -> FrontendOutput:
        """Flow t->t+1 and left disparity at t for uint8 grey or RGB images at the camera's size.

        ``prepared``: :meth:`prepare` of these very ``left_t`` / ``right_t`` arrays (else ignored), whose
        disparity is used instead of computing it again. ``motion_prior``: a guess of ``T(t->t+1)`` (4x4; a
        sequence passes the previous pair's motion): DIS then runs on ``left_t1`` pre-warped by the flow that
        the guess and the disparity predict (:meth:`prior_flow`), so it measures small residuals instead of the
        large, depth-dependent flow of the road near the car, which its translation-only patches follow badly
        (docs/classical-frontend.md). Raises ``ImageError`` for an unusable image (wrong shape or dtype, NaN),
        images of different sizes, or images that do not match the camera.
        """
        started = time.perf_counter()
        if prepared is not None and not (prepared.left is left_t and prepared.right is right_t):
            prepared = None
        timings: dict[str, float] = {}
        if prepared is None:
            grey = self._grey((left_t, right_t, left_t1), ("left_t", "right_t", "left_t1"), camera)
        else:
            grey = [prepared.grey_left, None, *self._grey((prepared.grey_left, left_t1), ("left_t", "left_t1"), camera)[1:]]
        timings["frontend_prep"] = (time.perf_counter() - started) * 1e3
        maps = self.map_size(*camera.size)  # the size of the flow and disparity it returns

        def timed_disparity() -> tuple[np.ndarray, np.ndarray]:
            t0 = time.perf_counter()
            result = self.disparity(grey[0], grey[1], maps)
            timings["disparity"] = (time.perf_counter() - t0) * 1e3
            return result

        def timed_flow(prior: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
            t0 = time.perf_counter()
            flow, valid = self.flow(grey[0], grey[2], prior, maps)
            valid &= self.border_mask(*valid.shape)
            timings["flow"] = (time.perf_counter() - t0) * 1e3
            return flow, valid

        if motion_prior is not None:  # the flow's guess needs the disparity first
            disparity, disparity_valid = (prepared.disparity, prepared.valid) if prepared else timed_disparity()
            t0 = time.perf_counter()
            prior = self.prior_flow(disparity, disparity_valid, camera, motion_prior)
            timings["flow_prior"] = (time.perf_counter() - t0) * 1e3
            flow, flow_valid = timed_flow(prior)
        elif prepared is not None:
            (disparity, disparity_valid), (flow, flow_valid) = (prepared.disparity, prepared.valid), timed_flow()
        elif self.config.concurrent:
            # SGBM on a helper thread while DIS (itself two threads) runs here: at native size the front end
            # was the pipeline's slowest stage with a core to spare, and a single 448x128 step takes ~32
            # instead of ~40 ms (docs/benchmarks.md, "Speed")
            (disparity, disparity_valid), (flow, flow_valid) = concurrently(timed_disparity, timed_flow)
        else:
            (disparity, disparity_valid), (flow, flow_valid) = timed_disparity(), timed_flow()
        if motion_prior is None and self._retry_unguided(flow_valid):
            flow, flow_valid = self._rotation_guided_retry(grey[0], grey[2], camera, disparity, disparity_valid,
                                                           (flow, flow_valid), timed_flow, timings)
        return FrontendOutput(flow=flow, disparity=disparity, flow_valid=flow_valid,
                              disparity_valid=disparity_valid, timings_ms=timings)
