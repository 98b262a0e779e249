"""The guide of a pair that has no previous motion: its motion from sparse corners (KLT, then PnP on the prepared
disparity, the OpenCV peer's step), tracked again from a yaw search's rotation where KLT loses a sharp turn."""
from __future__ import annotations

import math
import numpy as np

from ...camera import Camera
from ...geometry.rotation_search import search_yaw
from ...geometry.sparse_pnp import SparsePnPConfig, sparse_pnp_motion
from .sizes import resize_disparity
from .stereo import PreparedDisparity

# The sparse estimate only has to bring DIS close: a quarter of the peer's corners, whose KLT cost goes with them
# (docs/benchmarks.md, "Motion prior")
GUIDE_PNP = SparsePnPConfig(max_corners=500)
# Below this a yaw search's rotation alone is no guide worth warping by: unguided DIS follows small turns
YAW_GUIDE_MIN_DEG = 1.0


def sparse_motion(prepared: PreparedDisparity, following: np.ndarray, camera: Camera, yaw_search: bool,
                  rotation_alone: bool) -> np.ndarray | None:
    """``T(t->t+1)`` from sparse corners of the prepared frame tracked into ``following`` (grey ``left_t1`` at the
    camera's size), or None. Where KLT loses the corners and ``yaw_search`` is set, they are tracked again from a
    yaw search's rotation, and with ``rotation_alone`` that rotation alone guides (where it turns by at least
    ``YAW_GUIDE_MIN_DEG``)."""
    disparity, valid = prepared.disparity, prepared.valid
    if (disparity.shape[1], disparity.shape[0]) != camera.size:  # a map at the working size: corners are not
        disparity, valid = resize_disparity(disparity, valid, camera.size)
    depth = camera.depth_from_disparity(disparity)
    sparse = sparse_pnp_motion(prepared.grey_left, following, depth, valid, camera, GUIDE_PNP)
    if sparse.pose is not None or not yaw_search:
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
