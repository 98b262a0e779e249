"""The estimator: one stereo frame pair in, relative pose + inlier mask + depth out.

``Estimator`` does one pair (``prepare`` / ``measure`` / ``solve``) and keeps no state of a sequence: which guide
each pair of a sequence gets, the chain restarts, warm starts and the window are the sequence layer's
(:mod:`egomotion.odometry`). One implementation shared by the CLI, the zenoh worker and the batch service.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from .camera import Camera
from .frontends.base import Frontend, FrontendOutput, uses_right_image
from .geometry.exact import ExactRefinementConfig, refine_pose_exact
from .geometry.ransac import RansacConfig, ransac_motion_field
from .geometry.so3 import so3_exp
from .geometry.window import WindowConfig
from .guide import UNGUIDED, PairGuide, guiding_pose
from .images import ImageError, normalize_image, resize
from .motion import Motion

PAPER_SIZE = (448, 128)  # (width, height), the paper's processing size


@dataclass
class EstimatorConfig:
    """Settings of the estimator; defaults follow the paper plus exact refinement. What each default was measured
    to give is in docs/benchmarks.md."""

    size: tuple[int, int] | None = PAPER_SIZE  # processing (width, height); None = native
    ransac: RansacConfig = field(default_factory=RansacConfig)
    exact: ExactRefinementConfig = field(default_factory=ExactRefinementConfig)
    linear_only: bool = False  # True: the paper's first-order model only (no exact refinement)
    # RANSAC's least-squares refits refine the *linear* estimate; the exact refinement starts from the best
    # hypothesis just as well and re-selects its own inliers, so they are skipped before it (same t_rel, a
    # quarter of RANSAC's time). True keeps them.
    refit_before_exact: bool = False
    # Before exact refinement (which re-selects its own inliers from every valid pixel) RANSAC's hypothesis
    # search scores this many random valid pixels instead of all (only when ``ransac.max_points`` is None): the
    # same t_rel for a fifth less RANSAC time. None scores all of them; the final inlier mask always covers every
    # valid pixel.
    search_points_before_exact: int | None = 5000
    # A sequence's previous motion as the flow guess of the next pair (front ends that take one: the classical
    # DIS then runs on the pre-warped next image), which removes DIS's pull towards zero flow and keeps a lead
    # vehicle out of the pose. False: every pair on its own, as in the paper.
    motion_prior: bool = True
    # The chain of priors restarts (no prior) at every pair whose first frame's index is a multiple of this, so a
    # sequence split into chunks at those frames (processes, Ray actors) gives one process's motions exactly, on
    # any number of cores (egomotion.odometry.chain). 8 keeps the chunks of two processes within 4 pairs of each
    # other for about the t_rel of an unbroken chain.
    motion_prior_block: int = 8
    # A pair that gets no prior although the estimator uses priors (a chain's first pair, the first after a skipped
    # frame, a single step) is guided by a sparse estimate of its own motion instead (the front end's
    # ``sparse_motion``: KLT on 500 corners + PnP on this pair's disparity). It uses the pair's own frames only,
    # so split runs still give one process's motions.
    sparse_guided_restarts: bool = True
    # Windowed refinement (egomotion.odometry.window): each pair's pose refined with the pairs after it over the
    # dense inliers' tracks, this many pairs together; 0 (or 1) is off. Off by default: its gain in t_rel did not
    # pay for its cost. Not with linear_only.
    window: int = 0
    window_config: WindowConfig = field(default_factory=WindowConfig)

    def __post_init__(self) -> None:
        if self.motion_prior_block < 1:
            raise ValueError(f"motion_prior_block must be >= 1, got {self.motion_prior_block}")
        if self.window < 0:
            raise ValueError(f"window must be >= 0, got {self.window}")

    def describe(self) -> dict:
        """A JSON-able summary, recorded with every result."""
        return {
            "size": "native" if self.size is None else f"{self.size[0]}x{self.size[1]}",
            "ransac": vars(self.ransac).copy(),
            "exact": None if self.linear_only else vars(self.exact).copy(),
            "linear_only": self.linear_only,
            "refit_before_exact": self.refit_before_exact,
            "search_points_before_exact": self.search_points_before_exact,
            "motion_prior": self.motion_prior,
            "motion_prior_block": self.motion_prior_block,
            "sparse_guided_restarts": self.sparse_guided_restarts,
            "window": self.window,
            **({"window_config": vars(self.window_config).copy()} if self.window > 1 else {}),
        }


@dataclass
class Measurement:
    """The front end's output for one step, at the processing resolution, waiting for the geometry."""

    output: FrontendOutput
    camera: Camera  # at the processing resolution
    timings_ms: dict[str, float]  # preprocess and the front end's stages
    measure_ms: float  # wall time of Estimator.measure
    # the caller's left_t1 array (a reference, never read): solve() takes a prepared frame as this pair's t+1 only
    # if it was made from this very array
    left_t1: np.ndarray | None = None
    guide: np.ndarray | None = None  # the 4x4 T(t->t+1) the front end was guided by (None: unguided)


@dataclass
class PreparedFrame:
    """A stereo frame made ready for the step that starts at it, before the next frame exists
    (:meth:`Estimator.prepare`)."""

    left: np.ndarray  # the arrays it was made from: measure() uses it for these very arrays only
    right: np.ndarray | None
    camera: Camera
    images: tuple[np.ndarray, np.ndarray | None]  # left and right at the processing size
    frontend_state: Any  # the front end's per-frame work (classical: SGBM disparity), or None
    prepare_ms: float

    def belongs_to(self, left: np.ndarray, right: np.ndarray | None, camera: Camera) -> bool:
        return self.left is left and self.right is right and self.camera == camera


class Estimator:
    """Runs a front end and the motion-field geometry on one stereo step."""

    def __init__(self, frontend: Frontend, config: EstimatorConfig | None = None) -> None:
        self.frontend = frontend
        self.config = config or EstimatorConfig()
        # The last step's left_t1 (a copy of the input, and prepared): in a sequence it is the next step's left_t,
        # which then skips its resize (~0.6 ms at 448x128). A copy, so a caller reusing its buffer cannot fool it.
        self._last_left_t1: tuple[np.ndarray, Camera, np.ndarray] | None = None

    def processing_camera(self, camera: Camera) -> Camera:
        """The camera at the processing resolution."""
        return camera if self.config.size is None else camera.scaled(*self.config.size)

    def _prepare(self, image: np.ndarray, name: str, camera: Camera) -> np.ndarray:
        image = normalize_image(image, name)
        if (image.shape[1], image.shape[0]) != camera.size:
            raise ImageError(
                f"{name}: size {image.shape[1]}x{image.shape[0]} does not match the camera's "
                f"{camera.width}x{camera.height}"
            )
        if self.config.size is not None:
            image = resize(image, *self.config.size)
        return image

    def _prepare_right(self, right: np.ndarray | None, camera: Camera) -> np.ndarray | None:
        """``right_t`` prepared, or None when the front end ignores it (then it is not resized and may be None)."""
        if not self.uses_right_image:
            return None
        if right is None:
            raise ImageError(f"right_t: the {self.frontend.name} front end needs the right image")
        return self._prepare(right, "right_t", camera)

    def step(self, left_t: np.ndarray, right_t: np.ndarray | None, left_t1: np.ndarray, camera: Camera,
             prepared: PreparedFrame | None = None, guide: PairGuide = UNGUIDED,
             following: PreparedFrame | None = None) -> Motion:
        """Estimate ``T(t->t+1)`` from the stereo pair at t and the left image at t+1 (``prepared``, ``guide``: see
        :meth:`measure`; ``following``: see :meth:`solve`)."""
        return self.solve(self.measure(left_t, right_t, left_t1, camera, prepared, guide), following)

    @property
    def uses_following_disparity(self) -> bool:
        """Whether :meth:`solve` uses the t+1 frame's disparity (``ExactRefinementConfig.symmetric_disparity``, with
        the exact refinement and a front end whose prepared frame holds a disparity map): a sequence then prepares
        each frame before solving the pair that ends at it, and hands it on as the next pair's ``prepared``."""
        return (self.config.exact.symmetric_disparity and not self.config.linear_only
                and hasattr(self.frontend, "prepared_disparity") and hasattr(self.frontend, "prepare"))

    @property
    def uses_motion_prior(self) -> bool:
        """Whether a pair's ``guide`` is ever used: configured so, not ``linear_only`` (the paper's pipeline, every
        pair on its own; its first-order motions are also too biased to guide the flow), and the front end takes
        a motion prior."""
        return (self.config.motion_prior and not self.config.linear_only
                and bool(getattr(self.frontend, "uses_motion_prior", False)))

    @property
    def uses_right_image(self) -> bool:
        """False when the front end ignores the right image (``right_t`` may then be None)."""
        return uses_right_image(self.frontend)

    def prepare(self, left: np.ndarray, right: np.ndarray | None, camera: Camera) -> PreparedFrame:
        """Do now what the step that starts at this frame needs from it alone: validate and resize its
        images and, where the front end can (the classical one: its SGBM disparity), the front end's
        per-frame work. For live streams, between frames: the worker calls it once a result is out, so
        the next frame's step skips that work (``step(..., prepared=...)``; the motion is identical)."""
        started = time.perf_counter()
        cam = self.processing_camera(camera)
        images = (self._prepare(left, "left_t", camera), self._prepare_right(right, camera))
        prepare = getattr(self.frontend, "prepare", None)
        state = prepare(images[0], images[1], cam) if prepare is not None else None
        return PreparedFrame(left, right, camera, images, state, (time.perf_counter() - started) * 1e3)

    def measure(self, left_t: np.ndarray, right_t: np.ndarray | None, left_t1: np.ndarray,
                camera: Camera, prepared: PreparedFrame | None = None, guide: PairGuide = UNGUIDED) -> Measurement:
        """The first half of :meth:`step`: validate and resize the images, run the front end.

        ``prepared``: :meth:`prepare` of these very ``left_t`` / ``right_t`` arrays (by identity; any other
        prepared frame is ignored), whose work is then not repeated. ``guide``: the pair's guesses of
        ``T(t->t+1)`` (the sequence layer's :meth:`egomotion.odometry.SequenceOdometry.guide`), used by front ends
        that take one and only when :attr:`uses_motion_prior`. With a ``guide.prior`` the front end starts from it.
        Without one, an estimator with :attr:`sparse_guides` guides the pair by a sparse estimate of its own motion
        (timing ``sparse_guide``: its corners, else the motion its images agree with, ``guide.restart_fallback``
        scored beside it), or where that finds nothing by ``guide.restart_fallback``, rather than by nothing.
        Calls must come in sequence order from one thread at a time (the resize cache and the front end's buffers
        are per estimator); :meth:`solve` may run on another thread
        meanwhile, which is how :func:`egomotion.odometry.estimate_sequence` overlaps the front end of one pair
        with the geometry of the previous one."""
        if guide.prior is None and self.sparse_guides:
            return self._sparse_guided_measure(left_t, right_t, left_t1, camera, prepared, guide.restart_fallback)
        return self._measure(left_t, right_t, left_t1, camera, prepared, guide.prior)

    @property
    def sparse_guides(self) -> bool:
        """Whether a pair without a prior is guided by the front end's sparse estimate of its motion
        (``config.sparse_guided_restarts``, for estimators that use priors)."""
        return (self.config.sparse_guided_restarts and self.uses_motion_prior
                and hasattr(self.frontend, "sparse_motion") and hasattr(self.frontend, "prepare"))

    def _sparse_guided_measure(self, left_t: np.ndarray, right_t: np.ndarray | None, left_t1: np.ndarray,
                               camera: Camera, prepared: PreparedFrame | None,
                               fallback: np.ndarray | None = None) -> Measurement:
        """The pair's disparity (prepared ahead, or here), a sparse estimate of its motion on it, then the front
        end guided by that estimate when it may guide (:func:`egomotion.guide.guiding_pose`), else by ``fallback``
        where there is one, else unguided."""
        started = time.perf_counter()
        made_here = prepared is None or not prepared.belongs_to(left_t, right_t, camera)
        if made_here:
            prepared = self.prepare(left_t, right_t, camera)
        guiding = time.perf_counter()
        following = self._prepare(left_t1, "left_t1", camera)  # resized once, for the guess and the front end
        # a pair whose corners give no pose is guided by a search scored beside the fallback, or by the fallback
        prior = self._own_guide(prepared, following, camera, fallback=fallback)
        if prior is None:
            prior = fallback
        guide_ms = (time.perf_counter() - guiding) * 1e3
        measurement = self._measure(left_t, right_t, left_t1, camera, prepared, prior, following)
        timings = measurement.timings_ms
        timings["sparse_guide"] = guide_ms
        if made_here:  # the disparity was this step's own work, not done ahead
            timings.pop("prepared_ahead", None)
            timings["disparity"] = getattr(prepared.frontend_state, "prepare_ms", prepared.prepare_ms)
        measurement.measure_ms = (time.perf_counter() - started) * 1e3
        return measurement

    def _own_guide(self, prepared: PreparedFrame, following: np.ndarray, camera: Camera,
                   fallback: np.ndarray | None = None, corners_only: bool = False) -> np.ndarray | None:
        """The sparse estimate of the pair's motion that guides it (``following``: ``left_t1`` prepared), or None
        where there is none or it may not guide (:func:`egomotion.guide.guiding_pose`); ``fallback`` and
        ``corners_only`` as the front end's ``sparse_motion`` takes them."""
        guess = self.frontend.sparse_motion(prepared.frontend_state, following, self.processing_camera(camera),
                                            fallback=fallback, corners_only=corners_only)
        return guiding_pose(guess)

    def guides_itself(self, left_t: np.ndarray, right_t: np.ndarray | None, left_t1: np.ndarray,
                      camera: Camera) -> bool:
        """Whether this pair, at a chain's restart, is guided by its own sparse estimate whatever came before it,
        i.e. needs no ``restart_fallback`` (True too for estimators without sparse guides, which have no
        fallback). A run that starts at such a restart gives one process's motions from there on
        (:func:`egomotion.odometry.warm_start_position`)."""
        if not self.sparse_guides:
            return True
        prepared = self.prepare(left_t, right_t, camera)
        following = self._prepare(left_t1, "left_t1", camera)
        return self._own_guide(prepared, following, camera, corners_only=True) is not None

    def _measure(self, left_t: np.ndarray, right_t: np.ndarray | None, left_t1: np.ndarray, camera: Camera,
                 prepared: PreparedFrame | None, prior: np.ndarray | None,
                 prepared_left_t1: np.ndarray | None = None) -> Measurement:
        """:meth:`measure` for one front-end pass with the given prior (or none); ``prepared_left_t1``: ``left_t1``
        already validated and resized by the caller."""
        started = time.perf_counter()
        cam = self.processing_camera(camera)
        if prepared is not None and not prepared.belongs_to(left_t, right_t, camera):
            prepared = None
        cached = self._last_left_t1
        if prepared is not None:
            prepared_left_t, prepared_right_t = prepared.images
        else:
            if (cached is not None and cached[1] == camera and isinstance(left_t, np.ndarray)
                    and np.array_equal(cached[0], left_t)):
                prepared_left_t = cached[2]
            else:
                prepared_left_t = self._prepare(left_t, "left_t", camera)
            prepared_right_t = self._prepare_right(right_t, camera)
        if prepared_left_t1 is None:
            prepared_left_t1 = self._prepare(left_t1, "left_t1", camera)
        images = [prepared_left_t, prepared_right_t, prepared_left_t1]
        self._last_left_t1 = None
        if isinstance(left_t1, np.ndarray) and not np.shares_memory(images[2], left_t1):  # a resized copy
            self._last_left_t1 = (left_t1.copy(), camera, images[2])
        timings = {"preprocess": (time.perf_counter() - started) * 1e3}

        options: dict[str, Any] = {}
        if prepared is not None and prepared.frontend_state is not None:
            options["prepared"] = prepared.frontend_state
        if prior is not None and self.uses_motion_prior:
            options["motion_prior"] = prior
        out = self.frontend.predict(*images, cam, **options)
        timings.update(out.timings_ms)
        if prepared is not None:
            timings["prepared_ahead"] = prepared.prepare_ms  # spent before this step, not in its total
        return Measurement(out, cam, timings, (time.perf_counter() - started) * 1e3,
                           left_t1 if isinstance(left_t1, np.ndarray) else None,
                           options.get("motion_prior"))

    def _following_disparity(self, measurement: Measurement, following: PreparedFrame | None
                             ) -> tuple[np.ndarray, np.ndarray | None] | None:
        """The t+1 disparity and validity of the pair, from ``following`` where :attr:`uses_following_disparity`
        and it is :meth:`prepare` of this pair's very ``left_t1`` array, at the size of the pair's maps; else None."""
        if (following is None or not self.uses_following_disparity or measurement.left_t1 is None
                or following.left is not measurement.left_t1
                or self.processing_camera(following.camera) != measurement.camera
                or following.frontend_state is None):
            return None
        maps = self.frontend.prepared_disparity(following.frontend_state)
        if maps is None or maps[0].shape != measurement.output.disparity.shape:
            return None
        return maps

    def solve(self, measurement: Measurement, following: PreparedFrame | None = None) -> Motion:
        """The second half of :meth:`step`: RANSAC on the motion field, then the exact refinement.

        ``following``: :meth:`prepare` of the pair's t+1 frame (its ``left_t1`` array and that frame's right
        image), whose disparity the exact refinement then also fits where :attr:`uses_following_disparity`
        (``ExactRefinementConfig.symmetric_disparity``); ignored otherwise, and the motion is exactly that of a
        call without it. Stateless: safe to run on another thread than :meth:`measure`."""
        started = time.perf_counter()
        out, timings = measurement.output, dict(measurement.timings_ms)
        cam = map_camera(measurement.camera, out.disparity)  # the front end's maps may be at a working size below it

        def total() -> float:  # the time this step cost, both halves, whichever threads ran them
            return measurement.measure_ms + (time.perf_counter() - started) * 1e3

        def finished(motion: Motion) -> Motion:  # its maps at the processing size, whatever size they were made at
            judged = float(motion.valid_mask.mean())  # at the size it was judged at, before the enlargement
            motion = to_processing_size(replace(motion, judged_fraction=judged), measurement.camera)
            motion.timings_ms["total"] = total()
            return motion

        depth = cam.depth_from_disparity(out.disparity)
        shape = out.disparity.shape
        ident = {"frontend": self.frontend.name, "model_id": self.frontend.model_id}

        t0 = time.perf_counter()
        flow = np.ascontiguousarray(out.flow.transpose(2, 0, 1), dtype=np.float32)
        disparity = np.ascontiguousarray(out.disparity, dtype=np.float32)
        valid = out.valid_mask()
        ransac_config = self.config.ransac
        if not (self.config.linear_only or self.config.refit_before_exact):
            ransac_config = replace(ransac_config, refit_iterations=0)
        if (not self.config.linear_only and ransac_config.max_points is None
                and self.config.search_points_before_exact is not None):
            # the exact refinement re-selects its inliers among all valid pixels: RANSAC tests its own only on
            # the searched ones (and again on all, below, in the rare case the refinement fails)
            ransac_config = replace(ransac_config, max_points=self.config.search_points_before_exact,
                                    test_all_points=False)
        result = ransac_motion_field(flow, disparity, cam, valid=valid, config=ransac_config)
        timings["ransac"] = (time.perf_counter() - t0) * 1e3
        if not result.ok:
            return finished(Motion.no_estimate(result.reason or "RANSAC found no estimate", shape, depth, timings,
                                               **ident, valid_mask=valid))

        rotation = so3_exp(result.w)
        translation = result.v
        mask = result.inlier_mask
        if not self.config.linear_only:
            t0 = time.perf_counter()
            next_maps = self._following_disparity(measurement, following)
            refined = refine_pose_exact(flow, disparity, mask, cam, rotation, translation, self.config.exact,
                                        valid=valid, disparity_t1=None if next_maps is None else next_maps[0],
                                        valid_t1=None if next_maps is None else next_maps[1],
                                        starts=() if measurement.guide is None else (measurement.guide,))
            timings["exact"] = (time.perf_counter() - t0) * 1e3
            if refined.ok:
                rotation, translation = refined.rotation, refined.translation
                mask = refined.inlier_mask
            elif not ransac_config.test_all_points:  # the linear estimate stays: its mask over all valid pixels
                full = ransac_motion_field(flow, disparity, cam, valid=valid,
                                           config=replace(ransac_config, test_all_points=True))
                mask = full.inlier_mask if full.ok else mask
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rotation, translation
        mask_np = mask.astype(bool, copy=False)
        n_valid = max(int(valid.sum()), 1)
        return finished(Motion(
            status="ok", pose=pose, v=result.v, w=result.w,
            inlier_mask=mask_np, depth=depth, inlier_ratio=float(mask_np.sum()) / n_valid,
            timings_ms=timings, valid_mask=valid, **ident,
        ))


def map_camera(camera: Camera, disparity: np.ndarray) -> Camera:
    """The camera of a front end's maps (its ``disparity``, or any map of the same size): ``camera`` (the
    processing size), or scaled to the smaller size the front end made them at (``ClassicalConfig.
    maps_at_working_size``)."""
    height, width = disparity.shape[:2]
    return camera if (width, height) == camera.size else camera.scaled(width, height)


def to_processing_size(motion: Motion, camera: Camera) -> Motion:
    """``motion`` with its maps brought to ``camera``'s size where they were made smaller (nearest neighbour: a
    depth is never blended with an invalid 0, a mask stays a mask); the inlier ratio stays the working size's."""
    maps = [m for m in (motion.inlier_mask, motion.depth, motion.valid_mask) if m is not None]
    if not maps or (maps[0].shape[1], maps[0].shape[0]) == camera.size:
        return motion

    def up(image: np.ndarray | None) -> np.ndarray | None:
        if image is None:
            return None
        if image.dtype == bool:
            return cv2.resize(image.view(np.uint8), camera.size, interpolation=cv2.INTER_NEAREST).view(bool)
        return cv2.resize(image, camera.size, interpolation=cv2.INTER_NEAREST)

    return replace(motion, inlier_mask=up(motion.inlier_mask), depth=up(motion.depth), valid_mask=up(motion.valid_mask))
