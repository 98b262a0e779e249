"""The classical front end: OpenCV StereoSGBM disparity and DIS optical flow, with cheap consistency checks.

It makes the pipeline useful before any network is trained and is the honest baseline the learned
front end must beat. Every size-dependent parameter is given at KITTI's native width
(``REFERENCE_WIDTH`` = 1241 px) and scaled with the processing width, so one configuration serves
448x128 (the paper's size) and native 1226x370 / 1241x376 alike. See ``docs/classical-frontend.md``
for the reasoning behind each default.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Callable

import cv2
import numpy as np

from ..camera import REFERENCE_WIDTH, Camera  # the size-dependent defaults below are for it
from ..concurrency import concurrently
from ..geometry.rigid_flow import rigid_flow
from ..geometry.rotation_search import search_yaw
from ..geometry.sparse_pnp import SparsePnPConfig, sparse_pnp_motion
from ..images import ImageError, normalize_image, to_gray
from .base import FrontendOutput


# The sparse estimate that guides a pair without a previous motion only has to bring DIS close: a quarter of the
# peer's corners, whose KLT cost goes with them (500 and 250 gave the pooled t_rel of 2000; docs/benchmarks.md)
GUIDE_PNP = SparsePnPConfig(max_corners=500)
# Below this a yaw search's rotation alone is no guide worth warping by: unguided DIS follows small turns
YAW_GUIDE_MIN_DEG = 1.0

SGBM_MODES = {"sgbm": cv2.StereoSGBM_MODE_SGBM, "3way": cv2.StereoSGBM_MODE_SGBM_3WAY,
              "hh": cv2.StereoSGBM_MODE_HH, "hh4": cv2.StereoSGBM_MODE_HH4}
DIS_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


def halvings(width: int, max_width: int | None) -> int:
    """How many times an image this wide is halved to be at most ``max_width`` wide (0 for None)."""
    scale = 0
    while max_width is not None and width / 2 ** scale > max_width:
        scale += 1
    return scale


def halved_size(width: int, height: int, scale: int) -> tuple[int, int]:
    """(width, height) of an image halved ``scale`` times (rounded)."""
    return (width, height) if scale == 0 else (int(round(width / 2 ** scale)), int(round(height / 2 ** scale)))


def resize_disparity(disparity: np.ndarray, valid: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A disparity map and its validity brought to ``size`` (width, height), in that size's pixels: bilinear over
    the valid pixels only, valid where every pixel it interpolates from is."""
    width = size[0]
    weight = valid.astype(np.float32)
    both = cv2.resize(cv2.merge((disparity * weight, weight)), size, interpolation=cv2.INTER_LINEAR)
    resized_valid = both[..., 1] > 0.999
    resized = both[..., 0]
    resized *= np.float32(width / disparity.shape[1])
    resized[~resized_valid] = 0.0
    return np.ascontiguousarray(resized), resized_valid


def dis_coarsest_scale(width: int, height: int, patch_size: int) -> int:
    """The coarsest pyramid level OpenCV's DIS starts from on an image this size (its ``calc``: the level where
    the longer side still spans about 4 patches, and the shorter one at least one patch). Large residual flows are
    found there: each level fewer halves the largest displacement DIS recovers."""
    return min(int(math.log(max(width, height) / (4.0 * patch_size)) / math.log(2.0) + 0.5),
               int(math.log(min(width, height) / patch_size) / math.log(2.0)))


def inset_keeping_pyramid(width: int, height: int, inset: int, patch_size: int) -> tuple[int, int]:
    """(rows, columns) to leave out on each side, at most ``inset``, of a crop on which DIS keeps the whole image's
    coarsest pyramid level: the shorter side's inset shrinks first (at 448x128 the 128 rows are exactly 16 patches
    of 8, the least that level needs), then the longer side's."""
    full = dis_coarsest_scale(width, height, patch_size)
    insets = [inset, inset]  # rows, columns

    def level() -> int:
        return dis_coarsest_scale(width - 2 * insets[1], height - 2 * insets[0], patch_size)

    for side in ((0, 1) if height <= width else (1, 0)):
        while insets[side] > 0 and level() < full:
            insets[side] -= 1
    return insets[0], insets[1]


def inside_border(height: int, width: int, margin: int) -> np.ndarray:
    """True at least ``margin`` pixels away from every image side (all False if nothing is)."""
    inside = np.zeros((height, width), dtype=bool)
    if 2 * margin < min(height, width):
        inside[margin:height - margin, margin:width - margin] = True
    return inside


@dataclass(frozen=True)
class ClassicalConfig:
    """Parameters of the classical front end (pixel quantities at ``REFERENCE_WIDTH``, scaled with the width).

    Disparity (StereoSGBM, 3-way): ``max_disparity`` (96 at 1241 px) covers objects down to ~4 m on KITTI
    (fx*b = 386 px m; at 448x128 the rounding to 16 gives 48 levels, ~2.9 m); 128 (~3 m native) measured the
    same pooled t_rel over 4 RANSAC seeds (2.138 against 2.130 %) for 15-20 % more native time (docs/benchmarks.md);
    ``block_size`` 5 at every size (3 and 7 measured the same on KITTI 06/00); ``p1``/``p2`` are OpenCV's
    recommended 8 and 32 times the window area; ``uniqueness``, ``speckle_*`` and ``disp12_max_diff`` (SGBM's
    built-in left-right check) reject ambiguous, isolated and left-right inconsistent matches. The images are
    padded on the left so the first ``numDisparities`` columns get a disparity too.

    Flow (DIS): ``dis_preset`` with its finest pyramid level at full resolution, or halved until it is at
    most ``dis_finest_width`` px wide (the presets stop 4x below full resolution, which smooths and shrinks
    large flows: at 448x128 the full-resolution level halves the error against KLT tracks and removes a 1-2 %
    under-estimate of large flows). ``fb_threshold`` is the forward-backward consistency bound in px at the
    reference width (0 disables the check, which costs a second DIS pass). ``fb_patch_stride`` is the backward
    pass's patch stride (None: the preset's, 4 for ULTRAFAST): the check needs less precision than the flow
    itself, and stride 5 costs ~30 % less of that pass for the same t_rel at 448x128 (docs/benchmarks.md,
    "Tuning log").

    ``guided_flow_margin``: with a motion prior (``flow(..., prior=...)``) DIS runs only on the part of the image
    that ``border`` keeps, widened by this many px (at the reference width) on every side for its patches'
    support; None: on the whole image. Guided, the residual flow is small, so nothing is lost: pooled t_rel the
    same at 448x128 for pairs 1, 2 and 4 frames apart, for ~25 % less DIS time (docs/benchmarks.md, "Tuning log").
    Unguided pairs keep the whole image: their large flows near the bottom leave such a region.

    ``guided_retry_valid``: at 448x128 that crop (108 of 128 rows) costs DIS its coarsest pyramid level, which
    halves the residual it recovers; a prior off by more (a sharp turn's onset, pairs far apart, a bad previous
    estimate) then fails the forward-backward check almost everywhere. A guided pair whose flow passes the checks
    on fewer than this fraction of the pixels DIS saw is measured again on the crop that keeps the level
    (:func:`inset_keeping_pyramid`: every row at 448x128), and the result with more valid pixels is kept. KITTI's
    guided pairs stay far above the bound and pairs whose prior is far off far below it (docs/benchmarks.md,
    "Turns at 448x128"); None: no second pass. The crop is not always used: DIS's extra coarse level costs
    accuracy where the residual is small (synthetic turns with a good prior, same section).

    ``sparse_yaw_search``: when the sparse guide of a pair without a prior (:meth:`ClassicalFrontend.sparse_motion`)
    gets no pose (too few corners tracked, or no consistent PnP), it searches the yaw whose rotation homography
    best maps the next image onto this one (:func:`egomotion.geometry.rotation_search.search_yaw`), tracks again
    from where that rotation takes each corner, and if PnP still finds nothing guides the pair by the rotation
    alone (where it turns by at least ``YAW_GUIDE_MIN_DEG``). In a sharp turn (11 degrees a pair is ~140 px at
    KITTI's width) KLT's pyramid loses every corner and unguided DIS at native's working size does not converge
    either (docs/benchmarks.md, "Turns at native"). It runs only where KLT failed. False: such a pair runs
    unguided.

    ``unguided_retry_valid``: a pair measured without a prior (``--no-motion-prior``, ``linear_only``, or a guide
    the estimator found implausible) whose flow passes the checks on fewer than this fraction of the pixels inside
    the border is measured again guided by the rotation of a yaw search (as ``sparse_yaw_search``), and the result
    with more valid pixels is kept: in a sharp turn unguided DIS does not converge and keeps almost nothing, where
    an ordinary unguided pair keeps far more than this (docs/benchmarks.md, "Turns at native"). None: no retry.

    ``fb_patch_stride`` and ``guided_flow_margin`` apply only where DIS's finest level is the full image (448x128;
    not native, whose finest level is halved): there each patch already spans twice the image pixels, and both
    cost 3-4 % pooled t_rel at native with pairs 4 frames apart. There (images halved before DIS) the backward
    pass stops ``fb_reduced_level`` pyramid levels coarser than the forward one instead: a quarter of its cost,
    and pooled native t_rel the same (docs/benchmarks.md, "Native at the working size").

    ``disparity_max_width``: SGBM runs on the images halved until they are at most this wide (None: at full
    size), its disparity brought back to full size. At native size SGBM on the full images was the largest
    stage; halved, it costs a fifth for ~1 % pooled native t_rel (docs/benchmarks.md, "Native at the working size").

    ``maps_at_working_size``: where both DIS and SGBM work on halved images (native KITTI: wider than 640 px),
    ``predict`` returns the flow and disparity at that working size instead of bringing them back to the
    image's, and the geometry runs there (``Estimator``: its camera scaled, the depth and masks brought back to the
    processing size at the end). The maps carry nothing more at full size (they were interpolated up), and the
    geometry on a quarter of the pixels costs about half of a native pair (docs/benchmarks.md, "Native at the
    working size"). False: full-size maps, the geometry at full size.

    ``border`` (px at the reference width, ~5 % of the width) drops the image margins: there DIS patches
    lose support, SGBM's left columns match against padding, and the rectification residual is largest
    (the KITTI stereo pairs here are up to 0.5 px out of vertical alignment at the image sides). Pooled over
    KITTI 06 and 00 it lowers t_rel at both sizes (docs/benchmarks.md).
    """

    sgbm_mode: str = "3way"
    max_disparity: float = 96.0
    block_size: int = 5
    p1_factor: int = 8
    p2_factor: int = 32
    uniqueness: int = 10
    speckle_window: int = 100  # pixels at the reference width; scaled with the image area
    speckle_range: int = 2  # disparity levels (OpenCV multiplies by 16)
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63
    disparity_max_width: int | None = 640
    maps_at_working_size: bool = True
    dis_preset: str = "ultrafast"
    dis_finest_width: int = 640
    fb_threshold: float = 1.0
    fb_patch_stride: int | None = 5
    fb_reduced_level: int = 1
    border: float = 60.0
    guided_flow_margin: float | None = 32.0
    guided_retry_valid: float | None = 0.15
    sparse_yaw_search: bool = True
    unguided_retry_valid: float | None = 0.05
    concurrent: bool = True  # SGBM, forward and backward DIS of a pair on three threads (same result)

    def __post_init__(self) -> None:
        if self.sgbm_mode not in SGBM_MODES:
            raise ValueError(f"sgbm_mode must be one of {sorted(SGBM_MODES)}, got {self.sgbm_mode!r}")
        if self.dis_preset not in DIS_PRESETS:
            raise ValueError(f"dis_preset must be one of {sorted(DIS_PRESETS)}, got {self.dis_preset!r}")
        if self.disparity_max_width is not None and self.disparity_max_width < 16:
            raise ValueError(f"disparity_max_width must be >= 16 or None, got {self.disparity_max_width}")
        if self.dis_finest_width < 16:
            raise ValueError(f"dis_finest_width must be >= 16, got {self.dis_finest_width}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size must be a positive odd number, got {self.block_size}")
        if self.max_disparity <= 0:
            raise ValueError(f"max_disparity must be positive, got {self.max_disparity}")
        if self.fb_threshold < 0 or self.border < 0:
            raise ValueError("fb_threshold and border must be >= 0")
        if self.guided_flow_margin is not None and self.guided_flow_margin < 0:
            raise ValueError(f"guided_flow_margin must be >= 0 or None, got {self.guided_flow_margin}")
        if self.fb_reduced_level < 0:
            raise ValueError(f"fb_reduced_level must be >= 0, got {self.fb_reduced_level}")
        if self.guided_retry_valid is not None and not 0 <= self.guided_retry_valid <= 1:
            raise ValueError(f"guided_retry_valid must be in [0, 1] or None, got {self.guided_retry_valid}")
        if self.unguided_retry_valid is not None and not 0 <= self.unguided_retry_valid <= 1:
            raise ValueError(f"unguided_retry_valid must be in [0, 1] or None, got {self.unguided_retry_valid}")
        if self.fb_patch_stride is not None and self.fb_patch_stride < 1:
            raise ValueError(f"fb_patch_stride must be >= 1 or None, got {self.fb_patch_stride}")

    def model_id(self) -> str:
        """A short identifier that changes with every parameter."""
        fb = f"fb{self.fb_threshold:g}" if self.fb_threshold > 0 else "nofb"
        if self.fb_threshold > 0 and self.fb_patch_stride is not None:
            fb += f"s{self.fb_patch_stride}"
        if self.fb_threshold > 0 and self.fb_reduced_level:
            fb += f"r{self.fb_reduced_level}"
        return (f"sgbm-{self.sgbm_mode}-d{self.max_disparity:g}-b{self.block_size}-p{self.p1_factor}/{self.p2_factor}"
                f"-u{self.uniqueness}-s{self.speckle_window}/{self.speckle_range}-lr{self.disp12_max_diff}"
                f"-c{self.pre_filter_cap}"
                + (f"-w{self.disparity_max_width}" if self.disparity_max_width is not None else "")
                + ("" if self.maps_at_working_size else "-fullmaps")
                + f"+dis-{self.dis_preset}-w{self.dis_finest_width}"
                f"-{fb}-m{self.border:g}"
                + (f"-g{self.guided_flow_margin:g}" if self.guided_flow_margin is not None else "")
                + (f"-gr{self.guided_retry_valid:g}" if self.guided_retry_valid is not None else "")
                + ("" if self.sparse_yaw_search else "-noyaw")
                + (f"-ur{self.unguided_retry_valid:g}" if self.unguided_retry_valid is not None else ""))


class ClassicalFrontend:
    """StereoSGBM left disparity + DIS flow t->t+1, implementing the ``Frontend`` protocol."""

    name = "classical"
    uses_right_image = True
    uses_motion_prior = True  # predict() takes motion_prior (the Estimator passes it when configured to)
    fork_safe = True  # plain OpenCV state: a forked process may go on using it (egomotion.parallel)

    def __init__(self, config: ClassicalConfig | None = None, **overrides) -> None:
        base = config or ClassicalConfig()
        self.config = ClassicalConfig(**{**asdict(base), **overrides}) if overrides else base
        self.model_id = self.config.model_id()
        self._matchers: dict[int, tuple[cv2.StereoSGBM, int]] = {}
        self._dis: dict[tuple[int, str], cv2.DISOpticalFlow] = {}
        self._grids_size: tuple[int, int] | None = None
        self._grids: tuple[np.ndarray, np.ndarray] = (np.empty(0), np.empty(0))

    # -- parameters at a given size ------------------------------------------------------------
    def _scale(self, width: int) -> float:
        return width / REFERENCE_WIDTH

    def _matcher(self, width: int) -> tuple[cv2.StereoSGBM, int]:
        if width not in self._matchers:
            c, s = self.config, self._scale(width)
            num = max(16, int(math.ceil(c.max_disparity * s / 16.0)) * 16)
            area = c.block_size * c.block_size
            matcher = cv2.StereoSGBM_create(
                minDisparity=0, numDisparities=num, blockSize=c.block_size,
                P1=c.p1_factor * area, P2=c.p2_factor * area, disp12MaxDiff=c.disp12_max_diff,
                preFilterCap=c.pre_filter_cap, uniquenessRatio=c.uniqueness,
                speckleWindowSize=max(0, int(round(c.speckle_window * s * s))), speckleRange=c.speckle_range,
                mode=SGBM_MODES[c.sgbm_mode],
            )
            self._matchers[width] = (matcher, num)
        return self._matchers[width]

    def dis_finest_scale(self, width: int) -> int:
        """DIS's finest pyramid level at this width: 0 (full resolution) unless wider than ``dis_finest_width``."""
        return halvings(width, self.config.dis_finest_width)

    def flow_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) DIS works at: the image's, or halved :meth:`dis_finest_scale` times."""
        return halved_size(width, height, self.dis_finest_scale(width))

    def map_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) of the maps :meth:`predict` returns for images this size: the image's, or with
        ``maps_at_working_size`` the larger of DIS's and SGBM's working sizes when both are halved."""
        if not self.config.maps_at_working_size:
            return width, height
        return halved_size(width, height, min(self.dis_finest_scale(width), self.disparity_scale(width)))

    def _flow_engine(self, direction: str, reduced: bool) -> cv2.DISOpticalFlow:
        """The DIS engine, one per direction so forward and backward may run at once; ``reduced``: the images
        were halved first (then the backward pass stops ``fb_reduced_level`` levels coarser instead of taking a
        longer patch stride)."""
        key = (direction, reduced)
        if key not in self._dis:
            engine = cv2.DISOpticalFlow_create(DIS_PRESETS[self.config.dis_preset])
            engine.setFinestScale(self.config.fb_reduced_level if direction == "backward" and reduced else 0)
            if direction == "backward" and self.config.fb_patch_stride is not None and not reduced:
                engine.setPatchStride(self.config.fb_patch_stride)
            self._dis[key] = engine
        return self._dis[key]

    def _grid(self, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinate maps (float32), cached per size."""
        if self._grids_size != (height, width):
            self._grids = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
            self._grids_size = (height, width)
        return self._grids

    # -- the stages ------------------------------------------------------------------------------
    def disparity_scale(self, width: int) -> int:
        """How many times SGBM's images are halved at this width: 0 unless wider than ``disparity_max_width``."""
        return halvings(width, self.config.disparity_max_width)

    def disparity(self, left: np.ndarray, right: np.ndarray,
                  size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Left disparity (float32 px, 0 where invalid) and its validity mask, from grey uint8 images, at ``size``
        (width, height; None: the images'): SGBM at this size, or on the images halved :meth:`disparity_scale`
        times and brought to ``size`` (valid where every pixel it interpolates from is)."""
        height, width = left.shape
        size = size or (width, height)
        scale = self.disparity_scale(width)
        if scale == 0 and size == (width, height):
            return self._sgbm(left, right)
        small = halved_size(width, height, scale)
        disparity, valid = self._sgbm(cv2.resize(left, small, interpolation=cv2.INTER_AREA),
                                      cv2.resize(right, small, interpolation=cv2.INTER_AREA))
        return (disparity, valid) if small == size else resize_disparity(disparity, valid, size)

    def _sgbm(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        height, width = left.shape
        matcher, num = self._matcher(width)
        # Pad on the left so SGBM also matches the first ``num`` columns (it leaves them invalid otherwise);
        # matches that land in the padding are removed below.
        left_p = cv2.copyMakeBorder(left, 0, 0, num, 0, cv2.BORDER_REPLICATE)
        right_p = cv2.copyMakeBorder(right, 0, 0, num, 0, cv2.BORDER_REPLICATE)
        raw = matcher.compute(left_p, right_p)[:, num:]
        disparity = raw.astype(np.float32) * (1.0 / 16.0)
        columns = self._grid(height, width)[0]
        valid = (raw > 0) & (disparity <= columns)  # the match lies inside the right image
        disparity[~valid] = 0.0
        return disparity, valid

    def flow(self, left_t: np.ndarray, left_t1: np.ndarray, prior: np.ndarray | None = None,
             size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """DIS flow t->t+1 (float32 HxWx2, px) and its validity mask: the flow stays inside the image and,
        unless ``fb_threshold`` is 0, the backward flow at the target brings it back within the threshold.

        ``prior``: a flow guess (HxWx2 at the image's size or at :meth:`flow_size`, e.g. :meth:`prior_flow`).
        ``left_t1`` is then warped by it onto ``left_t`` and DIS (both passes, and the check) estimates only
        what the guess got wrong: the returned flow is that residual composed with the guess. Guided, DIS sees
        only :meth:`flow_region` (outside it the flow is 0 and invalid).

        Wider than ``dis_finest_width``, the images are halved first and everything (the warp, both passes, the
        check) runs at that size, the flow brought to ``size`` (width, height; None: the images') at the end, in
        its pixels: DIS's finest level is that size anyway, and full-size warps and checks cost ~19 ms of a native
        frame's CPU for nothing."""
        height, width = left_t.shape
        small = self.flow_size(width, height)
        out_size = size or (width, height)
        # the bound never drops below 0.25 px: DIS's own precision at small sizes
        threshold = max(self.config.fb_threshold * self._scale(width), 0.25) if self.config.fb_threshold > 0 else 0.0
        if small == (width, height):
            flow, valid = self._flow(left_t, left_t1, prior, threshold, reduced=False)
            if prior is not None and self._retry_with_pyramid(valid):
                again = self._flow(left_t, left_t1, prior, threshold, reduced=False, keep_pyramid=True)
                if again[1].sum() > valid.sum():
                    flow, valid = again
        else:
            factor = np.array([width / small[0], height / small[1]], dtype=np.float32)
            if prior is not None and prior.shape[:2] != (small[1], small[0]):
                prior = cv2.resize(prior, small, interpolation=cv2.INTER_LINEAR) / factor
            flow, valid = self._flow(cv2.resize(left_t, small, interpolation=cv2.INTER_AREA),
                                     cv2.resize(left_t1, small, interpolation=cv2.INTER_AREA), prior,
                                     threshold / float(factor[0]), reduced=True)
        if out_size == small:  # at DIS's size: the image's, or the working size (maps_at_working_size)
            return flow, valid
        flow = cv2.resize(flow, out_size, interpolation=cv2.INTER_LINEAR)
        flow *= np.array([out_size[0] / small[0], out_size[1] / small[1]], dtype=np.float32)
        valid = cv2.resize(valid.view(np.uint8), out_size, interpolation=cv2.INTER_NEAREST).view(bool)
        return flow, valid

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

    def _retry_with_pyramid(self, valid: np.ndarray) -> bool:
        """Whether a guided flow at full resolution (``valid``: its mask) lost so many pixels that the prior was
        likely off by more than the cropped pyramid reaches, and a crop keeping DIS's coarsest level differs."""
        fraction = self.config.guided_retry_valid
        height, width = valid.shape
        rows, cols = self.flow_region(height, width, guided=True)
        if fraction is None or (rows, cols) == self.flow_region(height, width, guided=True, keep_pyramid=True):
            return False
        return int(np.count_nonzero(valid)) < fraction * (rows.stop - rows.start) * (cols.stop - cols.start)

    def _flow(self, left_t: np.ndarray, left_t1: np.ndarray, prior: np.ndarray | None, threshold: float,
              reduced: bool, keep_pyramid: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`flow` at the images' own size (DIS's finest level); ``threshold``: the forward-backward bound
        in px here (0: no check); ``reduced``: the images are the halved ones; ``keep_pyramid``: see
        :meth:`flow_region`."""
        height, width = left_t.shape
        rows, cols = self.flow_region(height, width, guided=prior is not None and not reduced,
                                      keep_pyramid=keep_pyramid)
        whole = (rows.stop - rows.start, cols.stop - cols.start) == (height, width)
        grid_x, grid_y = self._grid(height, width)
        if not whole:
            grid_x, grid_y = grid_x[rows, cols], grid_y[rows, cols]
        source = left_t if whole else np.ascontiguousarray(left_t[rows, cols])
        if prior is not None:
            guess = prior if whole else prior[rows, cols]
            target = cv2.remap(left_t1, grid_x + guess[..., 0], grid_y + guess[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
        else:
            target = left_t1 if whole else np.ascontiguousarray(left_t1[rows, cols])
        forward_engine = self._flow_engine("forward", reduced)
        check = threshold > 0
        if check and self.config.concurrent:  # the backward pass on a helper thread while the forward runs here
            backward_engine = self._flow_engine("backward", reduced)
            backward, forward = concurrently(lambda: backward_engine.calc(target, source, None),
                                             lambda: forward_engine.calc(source, target, None))
        else:
            forward = forward_engine.calc(source, target, None)
            backward = self._flow_engine("backward", reduced).calc(target, source, None) if check else None
        # where each pixel lands in the images DIS saw (the region's own coordinates)
        map_x, map_y = grid_x + (forward[..., 0] - cols.start), grid_y + (forward[..., 1] - rows.start)
        seen_height, seen_width = source.shape
        valid = (map_x >= 0) & (map_x <= seen_width - 1) & (map_y >= 0) & (map_y <= seen_height - 1)
        if backward is not None:
            back_at = cv2.remap(backward, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            error = cv2.magnitude(forward[..., 0] + back_at[..., 0], forward[..., 1] + back_at[..., 1])
            valid &= error <= threshold
        if prior is not None:
            # x moves by the residual to x + r in the warped image, which is left_t1 at x + r + prior(x + r)
            forward += cv2.remap(prior, map_x + cols.start, map_y + rows.start, cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REPLICATE)
            end_x, end_y = grid_x + forward[..., 0], grid_y + forward[..., 1]
            # inside left_t1 itself: the warp replicated its border, where the residual matched nothing real
            valid &= (end_x >= 0) & (end_x <= width - 1) & (end_y >= 0) & (end_y <= height - 1)
        if whole:
            return forward, valid
        full_flow = np.zeros((height, width, 2), dtype=np.float32)
        full_valid = np.zeros((height, width), dtype=bool)
        full_flow[rows, cols], full_valid[rows, cols] = forward, valid
        return full_flow, full_valid

    def flow_region(self, height: int, width: int, guided: bool, keep_pyramid: bool = False) -> tuple[slice, slice]:
        """(rows, columns) that DIS sees: the whole image, or for a guided pair with ``guided_flow_margin`` set
        and DIS's finest level at full resolution, what the border keeps widened by that margin (scaled with the
        width); ``keep_pyramid``: less cropped where that crop would lower DIS's coarsest pyramid level
        (:func:`inset_keeping_pyramid`; the second pass of ``guided_retry_valid``)."""
        margin = self._border_px(width)
        if (not guided or self.config.guided_flow_margin is None or self.dis_finest_scale(width) > 0
                or 2 * margin >= min(height, width)):
            return slice(0, height), slice(0, width)
        inner = max(0, margin - int(round(self.config.guided_flow_margin * self._scale(width))))
        row_inset = column_inset = inner
        if keep_pyramid:  # DIS recovers what a stale prior got wrong at its coarsest level: keep that reach
            row_inset, column_inset = inset_keeping_pyramid(width, height, inner,
                                                            self._flow_engine("forward", False).getPatchSize())
        return slice(row_inset, height - row_inset), slice(column_inset, width - column_inset)

    def prior_flow(self, disparity: np.ndarray, valid: np.ndarray, camera: Camera, pose: np.ndarray) -> np.ndarray:
        """The flow that ``pose`` (T(t->t+1)) gives the static scene at this disparity, for :meth:`flow`'s
        ``prior``, at :meth:`flow_size` (where DIS uses it). Holes in the disparity take the mean of the valid
        disparity around them (a box of ~1/40 of the width), or none (infinitely far: rotation only) where there
        is none: the guess only has to bring DIS close, and it stays smooth across the holes instead of jumping
        to infinity. ``disparity`` and ``valid`` at the image's size (the camera's) or at :meth:`map_size`."""
        size = self.flow_size(camera.width, camera.height)
        given = (disparity.shape[1], disparity.shape[0])  # the image's size or the map size
        if given != size:  # sampled at the flow's size (nearest: no blending across holes), in its pixels
            disparity = cv2.resize(disparity, size, interpolation=cv2.INTER_NEAREST) * np.float32(size[0] / given[0])
            valid = cv2.resize(valid.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).view(bool)
        camera = camera.scaled(*size)
        height, width = disparity.shape
        box = max(3, (width // 40) | 1)
        weight = valid.astype(np.float32)
        # the valid disparity and its weight blurred in one pass (a 2-channel image)
        around = cv2.blur(cv2.merge((disparity.astype(np.float32, copy=False) * weight, weight)), (box, box))
        mean = around[..., 0] / np.maximum(around[..., 1], np.float32(0.05))  # no valid pixel around: ~0, far
        filled = np.where(valid, disparity, mean).astype(np.float32, copy=False)
        return rigid_flow(filled, camera, pose)

    def sparse_motion(self, prepared: "PreparedDisparity", left_t1: np.ndarray, camera: Camera,
                      rotation_alone: bool = True) -> np.ndarray | None:
        """``T(t->t+1)`` from sparse corners of the prepared frame tracked into ``left_t1`` (KLT, then PnP on this
        disparity: :func:`egomotion.geometry.sparse_pnp.sparse_pnp_motion`, the OpenCV peer's step; where KLT loses
        the corners, tracked again from a yaw search's rotation, or, with ``rotation_alone``, that rotation alone:
        ``sparse_yaw_search``), or None: the guide of a pair that has no previous motion (``Estimator``,
        ``EstimatorConfig.sparse_guided_restarts``; it passes ``rotation_alone=False`` where it has a better
        fallback, the previous motion at a chain's restart)."""
        following = self._grey((left_t1,), ("left_t1",), camera)[0]
        disparity, valid = prepared.disparity, prepared.valid
        if (disparity.shape[1], disparity.shape[0]) != camera.size:  # a map at the working size: corners are not
            disparity, valid = resize_disparity(disparity, valid, camera.size)
        depth = camera.depth_from_disparity(disparity)
        sparse = sparse_pnp_motion(prepared.grey_left, following, depth, valid, camera, GUIDE_PNP)
        if sparse.pose is not None or not self.config.sparse_yaw_search:
            return sparse.pose
        # a turn beyond KLT's reach: the images say which yaw it was; track again from where it takes each corner
        rotation = search_yaw(prepared.grey_left, following, camera)
        sparse = sparse_pnp_motion(prepared.grey_left, following, depth, valid, camera, GUIDE_PNP, rotation)
        if sparse.pose is not None or not rotation_alone:
            return sparse.pose
        if np.trace(rotation) > 1.0 + 2.0 * math.cos(math.radians(YAW_GUIDE_MIN_DEG)):
            return None  # about no turn: what unguided DIS handles anyway
        pose = np.eye(4)
        pose[:3, :3] = rotation  # no translation: DIS still measures it, as it would unguided
        return pose

    def _border_px(self, width: int) -> int:
        """``border`` in pixels at this width."""
        return int(round(self.config.border * self._scale(width)))

    def border_mask(self, height: int, width: int) -> np.ndarray:
        """True away from the image border (``border`` px at the reference width, scaled)."""
        return inside_border(height, width, self._border_px(width))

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


@dataclass(frozen=True, eq=False)
class PreparedDisparity:
    """``ClassicalFrontend.prepare``'s result: the disparity of one stereo pair, computed ahead of time."""

    left: np.ndarray  # the arrays it was computed from (predict uses it for these very arrays only)
    right: np.ndarray
    grey_left: np.ndarray
    disparity: np.ndarray
    valid: np.ndarray
    prepare_ms: float


__all__ = ["ClassicalConfig", "ClassicalFrontend", "PreparedDisparity", "REFERENCE_WIDTH"]
