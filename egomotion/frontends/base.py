"""The front-end interface: dense flow and disparity for the geometry, whichever model made them."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from ..camera import Camera


@dataclass
class FrontendOutput:
    """Dense predictions at the processing resolution (H x W of the input images), or at a smaller working size
    of the front end's (``ClassicalConfig.maps_at_working_size``: the geometry then runs there, its camera scaled
    by ``egomotion.estimator.map_camera``; every map of one output has the same size).

    ``flow``: float32 HxWx2, pixels, left image t -> t+1 (``(du, dv)``).
    ``disparity``: float32 HxW, pixels, left image at t, positive (KITTI: ``left[y,x] <-> right[y,x-d]``).
    ``flow_valid`` / ``disparity_valid``: optional bool HxW masks (``None`` = all valid).
    ``timings_ms``: time per stage, e.g. ``{"disparity": 4.1, "flow": 3.9}``.
    """

    flow: np.ndarray
    disparity: np.ndarray
    flow_valid: np.ndarray | None = None
    disparity_valid: np.ndarray | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)

    def valid_mask(self) -> np.ndarray:
        """Pixels usable by the geometry: valid flow, valid positive finite disparity."""
        # one isfinite on the sum (NaN or inf in any channel survives it): a reduction over the length-2
        # channel axis cost 8 ms at native size
        with np.errstate(invalid="ignore", over="ignore"):
            finite = np.isfinite(self.flow[..., 0] + self.flow[..., 1] + self.disparity)
        valid = (self.disparity > 0) & finite
        if self.flow_valid is not None:
            valid &= self.flow_valid
        if self.disparity_valid is not None:
            valid &= self.disparity_valid
        return valid


@runtime_checkable
class Frontend(Protocol):
    """Anything that turns (left_t, right_t, left_t+1) into flow and disparity."""

    name: str  # "classical", "learned", ...
    model_id: str  # identifies weights/parameters, reported with every result
    # False: predict() ignores right_t, which may then be None (a Monodepth-style disparity network sees the
    # left image only); sequence runs then skip reading and resizing the right images.
    uses_right_image: bool

    def predict(
        self, left_t: np.ndarray, right_t: np.ndarray | None, left_t1: np.ndarray, camera: Camera
    ) -> FrontendOutput:
        """Images are uint8 HxW or HxWx3 at the processing size; ``camera`` matches that size."""
        ...


def uses_right_image(frontend: Frontend) -> bool:
    """Whether ``frontend`` needs the right image (front ends that do not say so do)."""
    return bool(getattr(frontend, "uses_right_image", True))
