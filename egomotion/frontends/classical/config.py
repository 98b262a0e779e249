"""The classical front end's parameters: every pixel quantity at KITTI's native width (``REFERENCE_WIDTH`` =
1241 px), scaled with the processing width. docs/classical-frontend.md gives the reasoning behind each default."""
from __future__ import annotations

from dataclasses import dataclass

import cv2

from ...camera import REFERENCE_WIDTH

SGBM_MODES = {"sgbm": cv2.StereoSGBM_MODE_SGBM, "3way": cv2.StereoSGBM_MODE_SGBM_3WAY,
              "hh": cv2.StereoSGBM_MODE_HH, "hh4": cv2.StereoSGBM_MODE_HH4}
DIS_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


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

    ``sparse_photometric_search``: where KLT + PnP still find no pose, the guide is the forward motion (with the
    yaw search's rotation, or none) under which the next image, warped by the pair's SGBM depth, agrees with this
    one on the most textured pixels (:func:`egomotion.geometry.photometric_search.search_forward_motion`), the
    previous pair's motion at a chain's restart scored beside it. Unguided, or rotation alone, a lead vehicle at
    the rig's speed whose image hardly moves outweighs a world whose flow DIS loses at 2-3 m a pair; brightness
    under the wrong motion disagrees on the world, most of the image (docs/benchmarks.md, "Wide protocol"). It
    runs only where KLT failed twice. False: such a pair is guided by the rotation alone, or the previous motion.

    ``sparse_photometric_check``: where KLT + PnP do find a pose, that search (with PnP's rotation, or none, and
    PnP's pose beside them) checks it, and a forward motion at least 0.25 m from PnP's that the images agree with on
    at least 5 % more of the scored pixels guides the pair instead
    (:func:`egomotion.frontends.classical.sparse_guide.checked_pose`): PnP keeps the largest consistent set of
    corners, and a textured truck ahead at the rig's speed can give more tracked corners than the world behind it
    (at 448x128 some 50-100 corners are tracked at all). It costs the search at each restart of a chain.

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
    stage; halved, it costs a fifth, and with the sub-pixel refinement below it is also the more accurate
    (docs/benchmarks.md, "full-size SGBM at native").

    ``disparity_refine_iterations``: Gauss-Newton steps of a 1-D Lucas-Kanade alignment that refine SGBM's
    sub-pixel disparity, which its interpolation pulls towards whole pixels and, on KITTI's images, biases low
    (:func:`egomotion.frontends.classical.stereo.refine_subpixel`), over a ``disparity_refine_window`` px box (None:
    ``block_size``) at SGBM's working size. One step over 15 px: on the wide protocol over four RANSAC seeds the
    pooled t_rel falls 5 % on KITTI's conditions and a third on the synthetic ones, 105 of 120 conditions better
    and none clearly worse; 06 and 02 each 19-25 % lower (docs/benchmarks.md, "Sub-pixel disparity refinement"), for
    ~2.5 ms a pair. 0: SGBM's disparity as it is (the OpenCV peer's).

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
    disparity_refine_iterations: int = 1
    disparity_refine_window: int | None = 15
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
    sparse_photometric_search: bool = True
    sparse_photometric_check: bool = True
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

    def scale(self, width: int) -> float:
        """The factor from the reference width's pixels to this width's."""
        return width / REFERENCE_WIDTH

    def border_px(self, width: int) -> int:
        """``border`` in pixels at this width."""
        return int(round(self.border * self.scale(width)))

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
                + (f"-rf{self.disparity_refine_iterations}w{self.disparity_refine_window or self.block_size}"
                   if self.disparity_refine_iterations else "")
                + ("" if self.maps_at_working_size else "-fullmaps")
                + f"+dis-{self.dis_preset}-w{self.dis_finest_width}"
                f"-{fb}-m{self.border:g}"
                + (f"-g{self.guided_flow_margin:g}" if self.guided_flow_margin is not None else "")
                + (f"-gr{self.guided_retry_valid:g}" if self.guided_retry_valid is not None else "")
                + ("" if self.sparse_yaw_search else "-noyaw")
                + ("-ps" if self.sparse_photometric_search else "")
                + ("-pc" if self.sparse_photometric_check else "")
                + (f"-ur{self.unguided_retry_valid:g}" if self.unguided_retry_valid is not None else ""))
