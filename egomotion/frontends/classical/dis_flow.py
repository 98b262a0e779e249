"""The classical front end's optical flow: OpenCV's DIS, forward and backward with a consistency check, guided by a
motion prior's flow where there is one, on a crop of the image or all of it."""
from __future__ import annotations

import cv2
import numpy as np

from ...camera import Camera
from ...concurrency import concurrently
from ...geometry.arrays import pixel_coordinates
from ...geometry.rigid_flow import rigid_flow
from .config import DIS_PRESETS, ClassicalConfig
from .sizes import halved_size, halvings, inset_keeping_pyramid


class DisFlow:
    """DIS flow t->t+1 between grey uint8 images; the engines (one per direction, so both may run at once) are made
    once."""

    def __init__(self, config: ClassicalConfig) -> None:
        self.config = config
        self._dis: dict[tuple[str, bool], cv2.DISOpticalFlow] = {}

    def finest_scale(self, width: int) -> int:
        """DIS's finest pyramid level at this width: 0 (full resolution) unless wider than ``dis_finest_width``."""
        return halvings(width, self.config.dis_finest_width)

    def size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) DIS works at: the image's, or halved :meth:`finest_scale` times."""
        return halved_size(width, height, self.finest_scale(width))

    def flow(self, left_t: np.ndarray, left_t1: np.ndarray, prior: np.ndarray | None = None,
             size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """DIS flow t->t+1 (float32 HxWx2, px) and its validity mask: the flow stays inside the image and,
        unless ``fb_threshold`` is 0, the backward flow at the target brings it back within the threshold.

        ``prior``: a flow guess (HxWx2 at the image's size or at :meth:`size`, e.g. :meth:`prior_flow`).
        ``left_t1`` is then warped by it onto ``left_t`` and DIS (both passes, and the check) estimates only
        what the guess got wrong: the returned flow is that residual composed with the guess. Guided, DIS sees
        only :meth:`region` (outside it the flow is 0 and invalid).

        Wider than ``dis_finest_width``, the images are halved first and everything (the warp, both passes, the
        check) runs at that size, the flow brought to ``size`` (width, height; None: the images') at the end, in
        its pixels: DIS's finest level is that size anyway, and full-size warps and checks cost ~19 ms of a native
        frame's CPU for nothing."""
        height, width = left_t.shape
        small = self.size(width, height)
        out_size = size or (width, height)
        # the bound never drops below 0.25 px: DIS's own precision at small sizes
        threshold = max(self.config.fb_threshold * self.config.scale(width), 0.25) if self.config.fb_threshold > 0 else 0.0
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

    def _retry_with_pyramid(self, valid: np.ndarray) -> bool:
        """Whether a guided flow at full resolution (``valid``: its mask) lost so many pixels that the prior was
        likely off by more than the cropped pyramid reaches, and a crop keeping DIS's coarsest level differs."""
        fraction = self.config.guided_retry_valid
        height, width = valid.shape
        rows, cols = self.region(height, width, guided=True)
        if fraction is None or (rows, cols) == self.region(height, width, guided=True, keep_pyramid=True):
            return False
        return int(np.count_nonzero(valid)) < fraction * (rows.stop - rows.start) * (cols.stop - cols.start)

    def _flow(self, left_t: np.ndarray, left_t1: np.ndarray, prior: np.ndarray | None, threshold: float,
              reduced: bool, keep_pyramid: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`flow` at the images' own size (DIS's finest level); ``threshold``: the forward-backward bound
        in px here (0: no check); ``reduced``: the images are the halved ones; ``keep_pyramid``: see
        :meth:`region`."""
        height, width = left_t.shape
        rows, cols = self.region(height, width, guided=prior is not None and not reduced,
                                      keep_pyramid=keep_pyramid)
        whole = (rows.stop - rows.start, cols.stop - cols.start) == (height, width)
        grid_x, grid_y = pixel_coordinates(height, width)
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

    def region(self, height: int, width: int, guided: bool, keep_pyramid: bool = False) -> tuple[slice, slice]:
        """(rows, columns) that DIS sees: the whole image, or for a guided pair with ``guided_flow_margin`` set
        and DIS's finest level at full resolution, what the border keeps widened by that margin (scaled with the
        width); ``keep_pyramid``: less cropped where that crop would lower DIS's coarsest pyramid level
        (:func:`inset_keeping_pyramid`; the second pass of ``guided_retry_valid``)."""
        margin = self.config.border_px(width)
        if (not guided or self.config.guided_flow_margin is None or self.finest_scale(width) > 0
                or 2 * margin >= min(height, width)):
            return slice(0, height), slice(0, width)
        inner = max(0, margin - int(round(self.config.guided_flow_margin * self.config.scale(width))))
        row_inset = column_inset = inner
        if keep_pyramid:  # DIS recovers what a stale prior got wrong at its coarsest level: keep that reach
            row_inset, column_inset = inset_keeping_pyramid(width, height, inner,
                                                            self._flow_engine("forward", False).getPatchSize())
        return slice(row_inset, height - row_inset), slice(column_inset, width - column_inset)

    def prior_flow(self, disparity: np.ndarray, valid: np.ndarray, camera: Camera, pose: np.ndarray) -> np.ndarray:
        """The flow that ``pose`` (T(t->t+1)) gives the static scene at this disparity, for :meth:`flow`'s
        ``prior``, at :meth:`size` (where DIS uses it). Holes in the disparity take the mean of the valid
        disparity around them (a box of ~1/40 of the width), or none (infinitely far: rotation only) where there
        is none: the guess only has to bring DIS close, and it stays smooth across the holes instead of jumping
        to infinity. ``disparity`` and ``valid`` at the image's size (the camera's) or at the front end's map size."""
        size = self.size(camera.width, camera.height)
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

