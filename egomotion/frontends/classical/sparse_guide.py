"""The guide of a pair that has no previous motion: its motion from sparse corners (KLT, then PnP on the prepared
disparity, the OpenCV peer's step), checked against the forward motion under which the images agree best (a lead
vehicle's corners can outnumber the world's), tracked again from a yaw search's rotation where KLT loses a sharp
turn, and where both fail that forward motion itself."""
from __future__ import annotations

import math
import numpy as np

from ...camera import Camera
from ...geometry.photometric_search import search_forward_motion
from ...geometry.rotation_search import search_yaw
from ...geometry.sparse_pnp import SparsePnPConfig, sparse_pnp_motion
from .sizes import resize_disparity
from .stereo import PreparedDisparity

# The sparse estimate only has to bring DIS close: a quarter of the peer's corners, whose KLT cost goes with them
# (docs/benchmarks.md, "Motion prior")
GUIDE_PNP = SparsePnPConfig(max_corners=500)
# Below this a yaw search's rotation alone is no guide worth warping by: unguided DIS follows small turns
YAW_GUIDE_MIN_DEG = 1.0
# The photometric check replaces the corners' pose only by a forward motion at least this far from theirs (metres
# a pair: the search's coarse step), which the images agree with on at least this much more of their pixels: a
# different motion, not the search's coarser grid near the corners' more precise one
CHECK_MIN_FORWARD_M = 0.25
CHECK_MIN_GAIN = 0.05


def sparse_motion(prepared: PreparedDisparity, following: np.ndarray, camera: Camera, yaw_search: bool,
                  photometric_search: bool, fallback: np.ndarray | None = None,
                  corners_only: bool = False, photometric_check: bool = False) -> np.ndarray | None:
    """``T(t->t+1)`` from sparse corners of the prepared frame tracked into ``following`` (grey ``left_t1`` at the
    camera's size), or None; with ``photometric_check`` the first corners' pose is :func:`checked_pose`. Where KLT
    loses the corners and ``yaw_search`` is set, they are tracked again from a yaw search's rotation. Where that
    finds no pose either (and not ``corners_only``): with ``photometric_search``, the forward motion the images
    agree with best (:func:`search_forward_motion`, the ``fallback``, the previous pair's motion, scored beside
    it); without, None where there is a ``fallback`` (the caller's to use), else the yaw search's rotation alone
    (where it turns by at least ``YAW_GUIDE_MIN_DEG``)."""
    disparity, valid = prepared.disparity, prepared.valid
    if (disparity.shape[1], disparity.shape[0]) != camera.size:  # a map at the working size: corners are not
        disparity, valid = resize_disparity(disparity, valid, camera.size)
    depth = camera.depth_from_disparity(disparity)
    sparse = sparse_pnp_motion(prepared.grey_left, following, depth, valid, camera, GUIDE_PNP)
    if sparse.pose is not None:
        if photometric_check:
            return checked_pose(sparse.pose, prepared.grey_left, following, disparity, valid, camera)
        return sparse.pose
    rotation = None
    if yaw_search:  # a turn beyond KLT's reach: the images say which yaw it was; track again from where it takes
        rotation = search_yaw(prepared.grey_left, following, camera)
        sparse = sparse_pnp_motion(prepared.grey_left, following, depth, valid, camera, GUIDE_PNP, rotation)
        if sparse.pose is not None:
            return sparse.pose
    if corners_only:
        return None
    if photometric_search:
        rotations = [np.eye(3)] if rotation is None else [rotation, np.eye(3)]
        extra = [] if fallback is None else [fallback]
        return search_forward_motion(prepared.grey_left, following, disparity, valid, camera, rotations,
                                     extra).pose
    if fallback is not None or rotation is None:
        return None
    if np.trace(rotation) > 1.0 + 2.0 * math.cos(math.radians(YAW_GUIDE_MIN_DEG)):
        return None  # about no turn: what unguided DIS handles anyway
    pose = np.eye(4)
    pose[:3, :3] = rotation  # no translation: DIS still measures it, as it would unguided
    return pose


def checked_pose(pose: np.ndarray, grey: np.ndarray, following: np.ndarray, disparity: np.ndarray,
                 valid: np.ndarray, camera: Camera) -> np.ndarray:
    """The corners' ``pose``, or the forward motion (with their rotation, or none) that the images agree with
    clearly better (:func:`search_forward_motion`; at least ``CHECK_MIN_FORWARD_M`` from its forward translation and
    ``CHECK_MIN_GAIN`` more agreement). PnP keeps the largest consistent set of corners, and a lead vehicle near
    the camera can give more tracked corners than the whole world behind it (a textured truck ahead at the rig's
    speed, its image nearly still); under the vehicle's motion the world's pixels, most of the image, disagree."""
    # the identity beside the corners' rotation: a vehicle's corners give its relative rotation too
    found = search_forward_motion(grey, following, disparity, valid, camera, [pose[:3, :3], np.eye(3)], [pose])
    if found.pose is None or abs(found.pose[2, 3] - pose[2, 3]) < CHECK_MIN_FORWARD_M:
        return pose
    own = found.extra_agreements[0]  # the corners' pose, scored with the search's candidates
    return found.pose if not math.isfinite(own) or found.agreement >= own + CHECK_MIN_GAIN else pose
