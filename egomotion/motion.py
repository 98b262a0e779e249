"""The result of one estimator step: how the camera moved and which pixels were trusted."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

Status = Literal["ok", "no_estimate"]


def judged_pixels(valid_mask: np.ndarray | None, depth: np.ndarray | None) -> np.ndarray | None:
    """The pixels to draw as judged (inlier or rejected): ``valid_mask``, or where it is unknown (the OpenCV peer,
    frames saved without it) every pixel with a depth; None when neither is known."""
    if valid_mask is not None:
        return valid_mask
    return None if depth is None else depth > 0


@dataclass
class Motion:
    """Relative motion of the left camera from frame t to t+1.

    ``pose`` is ``T(t->t+1)``: the 4x4 pose of camera t+1 in camera t's frame (KITTI axes:
    x right, y down, z forward, metres). ``v``/``w`` are the motion-field translation and
    rotation (metres, radians over one frame). ``inlier_mask`` (bool) and ``depth`` (float32
    metres, 0 = invalid) are at the processing resolution. When ``status`` is ``no_estimate``,
    ``pose`` is the identity, ``reason`` says why, and the mask is all False.

    ``valid_mask`` (bool, same size) holds the pixels the geometry judged: valid flow and disparity inside
    the front end's border. The inliers are among them; ``valid_mask & ~inlier_mask`` are the pixels it
    rejected (moving objects, bad predictions), and pixels outside it were never judged. ``inlier_ratio``
    is inliers over valid pixels. None where the estimator does not say (the OpenCV peer). ``judged_fraction`` is
    the valid pixels' share of the image (a scalar, kept when the maps are dropped; None where unknown).

    A long run keeps the per-pixel maps (``inlier_mask``, ``depth``, ``valid_mask``) only of the motions it
    still needs them of (:meth:`without_maps`, ``estimate_sequence(keep_maps=...)``): elsewhere they are None.
    """

    status: Status
    pose: np.ndarray
    v: np.ndarray
    w: np.ndarray
    inlier_mask: np.ndarray | None
    depth: np.ndarray | None
    inlier_ratio: float
    timings_ms: dict[str, float] = field(default_factory=dict)
    reason: str | None = None
    frontend: str = ""
    model_id: str = ""
    valid_mask: np.ndarray | None = None
    judged_fraction: float | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @classmethod
    def no_estimate(cls, reason: str, shape: tuple[int, int], depth: np.ndarray | None = None,
                    timings_ms: dict[str, float] | None = None, frontend: str = "",
                    model_id: str = "", valid_mask: np.ndarray | None = None) -> "Motion":
        """An explicit "no estimate" result (never NaN): identity pose, empty mask."""
        return cls(
            status="no_estimate", pose=np.eye(4), v=np.zeros(3), w=np.zeros(3),
            inlier_mask=np.zeros(shape, dtype=bool),
            depth=np.zeros(shape, dtype=np.float32) if depth is None else depth,
            inlier_ratio=0.0, timings_ms=dict(timings_ms or {}), reason=reason,
            frontend=frontend, model_id=model_id, valid_mask=valid_mask,
        )

    def without_maps(self) -> "Motion":
        """This motion without its per-pixel maps (None): what a run keeps of a pair whose maps it has handed on
        (~3 MB a pair at KITTI's native size, so a whole sequence's would not fit in memory)."""
        return replace(self, inlier_mask=None, depth=None, valid_mask=None)

    def judged_mask(self) -> np.ndarray:
        """:func:`judged_pixels` of this motion."""
        judged = judged_pixels(self.valid_mask, self.depth)
        if judged is None:
            raise ValueError("this motion's per-pixel maps were dropped (Motion.without_maps): keep them to draw it")
        return judged
