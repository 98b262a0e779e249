"""Geometry: motion field, 3-point RANSAC, differentiable inlier refit, exact SE(3) refinement.

Conventions (ARCHITECTURE.md): pixels flow t->t+1, disparity in pixels (left image), ``Z = fx b / D``,
normalised ``x = (u - cx)/fx``, ``y = (v - cy)/fy``; ``v, w`` are the camera's displacement and rotation
over one frame, ``T(t->t+1) ~ [exp([w]x) | v]``. See docs/geometry.md.

Inference (RANSAC, exact refinement, rotations, sparse PnP, rigid flow) is numpy and OpenCV; the
differentiable parts that training needs (motion field, refit) are torch, loaded on first use, so importing
this package (or the classical pipeline) does not import torch.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .exact import ExactRefinementConfig, ExactResult, refine_pose_exact
from .ransac import RansacConfig, RansacResult, ransac_motion_field
from .rigid_flow import rigid_flow
from .so3 import hat, so3_exp, so3_log
from .sparse_pnp import SparseMotion, SparsePnPConfig, sparse_pnp_motion

if TYPE_CHECKING:  # the torch names, for type checkers and editors
    from .motion_field import disparity_from_flow, flow_from_disparity, intrinsics_tensor, normalized_grid
    from .refit import motion_rows, refit_motion

_TORCH_HOMES = {
    "disparity_from_flow": "motion_field", "flow_from_disparity": "motion_field",
    "intrinsics_tensor": "motion_field", "normalized_grid": "motion_field",
    "motion_rows": "refit", "refit_motion": "refit",
}

__all__ = sorted([
    "ExactRefinementConfig", "ExactResult", "refine_pose_exact", "RansacConfig", "RansacResult",
    "ransac_motion_field", "rigid_flow", "hat", "so3_exp", "so3_log", "SparseMotion", "SparsePnPConfig",
    "sparse_pnp_motion", *_TORCH_HOMES])


def __getattr__(name: str) -> Any:
    if name not in _TORCH_HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_TORCH_HOMES[name]}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return __all__
