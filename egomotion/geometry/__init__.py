"""Geometry: motion field, 3-point RANSAC, differentiable inlier refit, exact SE(3) refinement.

Conventions (ARCHITECTURE.md): pixels flow t->t+1, disparity in pixels (left image), ``Z = fx b / D``,
normalised ``x = (u - cx)/fx``, ``y = (v - cy)/fy``; ``v, w`` are the camera's displacement and rotation
over one frame, ``T(t->t+1) ~ [exp([w]x) | v]``. See docs/geometry.md.
"""
from .exact import ExactRefinementConfig, ExactResult, refine_pose_exact
from .motion_field import disparity_from_flow, flow_from_disparity, intrinsics_tensor, normalized_grid
from .ransac import RansacConfig, RansacResult, ransac_motion_field
from .refit import motion_rows, refit_motion
from .rigid_flow import rigid_flow
from .so3 import hat, so3_exp, so3_log
from .sparse_pnp import SparseMotion, SparsePnPConfig, sparse_pnp_motion

__all__ = [
    "ExactRefinementConfig", "ExactResult", "RansacConfig", "RansacResult", "disparity_from_flow",
    "flow_from_disparity", "hat", "intrinsics_tensor", "motion_rows", "normalized_grid", "ransac_motion_field",
    "refine_pose_exact", "refit_motion", "rigid_flow", "so3_exp", "so3_log", "SparseMotion", "SparsePnPConfig",
    "sparse_pnp_motion",
]
