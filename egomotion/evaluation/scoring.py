"""Per-image scoring and dataset tallies shared by the ``eval`` commands and the report.

Both go through these classes, so a number in ``report.json`` and the same number from
``egomotion eval flow|depth|inliers`` on the files the report wrote come from one code path.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .depth import (
    DepthErrors,
    DisparityErrors,
    depth_errors,
    depth_selection,
    disparity_errors,
    disparity_to_depth,
    mean_depth_errors,
    pool_disparity_errors,
    resize_disparity,
)
from .flow import FlowErrors, density, fill_invalid, flow_errors, resize_flow, summarize
from .inliers import resize_mask


def _fit(name: str, array: np.ndarray, height: int, width: int, resize: bool, kind: str) -> np.ndarray:
    if array.shape[:2] == (height, width):
        return array
    if not resize:
        raise ValueError(f"{name}: size {array.shape[1]}x{array.shape[0]} differs from the ground truth's "
                         f"{width}x{height} (pass --resize to rescale the prediction)")
    if kind == "flow":
        return resize_flow(array, width, height)
    if kind == "disparity":
        return resize_disparity(array, width, height)
    if kind == "mask":
        return resize_mask(array, width, height)
    import cv2

    return cv2.resize(np.asarray(array, dtype=np.float32), (width, height), interpolation=cv2.INTER_LINEAR)


def prepare_flow(pred: np.ndarray, pred_valid: np.ndarray | None, height: int, width: int,
                 resize: bool = False, name: str = "prediction") -> tuple[np.ndarray, np.ndarray]:
    """A dense, finite prediction at the GT size, and where it was valid before filling."""
    pred = np.asarray(pred, dtype=np.float32)
    valid = np.all(np.isfinite(pred), axis=2)
    if pred_valid is not None:
        valid &= np.asarray(pred_valid, dtype=bool)
    if not valid.any():
        raise ValueError(f"{name}: no valid flow pixel")
    if pred.shape[:2] != (height, width):
        filled = fill_invalid(pred, valid)
        pred = _fit(name, filled, height, width, resize, "flow")
        valid = _fit(name + " validity", valid, height, width, resize, "mask")
    return fill_invalid(pred, valid), valid


def prepare_disparity(pred: np.ndarray, height: int, width: int, resize: bool = False,
                      name: str = "prediction") -> tuple[np.ndarray, np.ndarray]:
    """A dense disparity at the GT size (holes filled from the nearest valid pixel) and its validity."""
    pred = np.asarray(pred, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(pred) & (pred > 0)
    if not valid.any():
        raise ValueError(f"{name}: no valid disparity pixel")
    if pred.shape != (height, width):
        pred = _fit(name, fill_invalid(pred, valid), height, width, resize, "disparity")
        valid = _fit(name + " validity", valid, height, width, resize, "mask")
    return fill_invalid(pred, valid), valid


def prepare_depth(pred: np.ndarray, height: int, width: int, name: str = "prediction") -> np.ndarray:
    """A dense depth prediction (holes filled from the nearest valid pixel); it must have the GT's size
    (depth cannot be rescaled like disparity: resize the disparity it came from instead)."""
    pred = np.asarray(pred, dtype=np.float64)
    if pred.shape != (height, width):
        raise ValueError(f"{name}: depth size {pred.shape[1]}x{pred.shape[0]} differs from the ground truth's "
                         f"{width}x{height}")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(pred) & (pred > 0)
    if not valid.any():
        raise ValueError(f"{name}: no valid depth pixel")
    return fill_invalid(pred, valid)


def prepare_mask(mask: np.ndarray, height: int, width: int, resize: bool = True) -> np.ndarray:
    """The inlier mask at the GT size (nearest neighbour)."""
    return _fit("inlier mask", np.asarray(mask, dtype=bool), height, width, resize, "mask")


@dataclass
class FlowTally:
    """Flow errors of a dataset, per image: all / noc, and optionally over inliers."""

    per_image: dict[str, dict[str, FlowErrors]] = field(default_factory=dict)
    densities: list[float] = field(default_factory=list)

    def add(self, name: str, pred: np.ndarray, pred_valid: np.ndarray | None, gt_all: np.ndarray,
            valid_all: np.ndarray, gt_noc: np.ndarray | None = None, valid_noc: np.ndarray | None = None,
            mask: np.ndarray | None = None, resize: bool = False) -> dict[str, FlowErrors]:
        height, width = gt_all.shape[:2]
        pred, covered = prepare_flow(pred, pred_valid, height, width, resize, name)
        result = {"all": flow_errors(pred, gt_all, valid_all)}
        if gt_noc is not None:
            result["noc"] = flow_errors(pred, gt_noc, valid_noc)
        if mask is not None:
            mask = prepare_mask(mask, height, width)
            result["all_inliers"] = flow_errors(pred, gt_all, valid_all, mask=mask)
            if gt_noc is not None:
                result["noc_inliers"] = flow_errors(pred, gt_noc, valid_noc, mask=mask)
        self.per_image[name] = result
        self.densities.append(density(covered, valid_all))
        return result

    def summary(self, per_image: bool = False) -> dict:
        keys = sorted({k for r in self.per_image.values() for k in r})
        out: dict = {"images": len(self.per_image),
                     "density": float(np.mean(self.densities)) if self.densities else None}
        for key in ("all", "noc"):
            if key in keys:
                out[key] = summarize(r[key] for r in self.per_image.values()).to_dict()
        if "all_inliers" in keys:
            inliers: dict = {}
            for key in ("all", "noc"):
                if f"{key}_inliers" not in keys:
                    continue
                inl = [r[f"{key}_inliers"] for r in self.per_image.values()]
                full = [r[key] for r in self.per_image.values()]
                inliers[key] = summarize(inl).to_dict()
                evaluated = sum(e.pixels for e in full)
                inliers[key]["inlier_fraction"] = sum(e.pixels for e in inl) / evaluated if evaluated else None
            out["inliers"] = inliers
        if per_image:
            out["per_image"] = {n: {k: e.to_dict() for k, e in r.items()} for n, r in self.per_image.items()}
        return out


@dataclass(frozen=True)
class DepthSetting:
    """One way of evaluating depth: a crop (``garg`` or None) and a cap in metres."""

    crop: str | None
    max_depth: float
    min_depth: float = 1e-3

    @property
    def key(self) -> str:
        return f"{self.crop or 'nocrop'}_cap{self.max_depth:g}"


@dataclass
class DepthTally:
    """Depth metrics (per image, then averaged) for several settings, with optional inlier masks,
    and disparity EPE / D1 when the ground truth is a disparity."""

    settings: tuple[DepthSetting, ...]
    median_scaling: bool = False
    per_image: dict[str, dict[str, DepthErrors]] = field(default_factory=dict)
    disparity: dict[str, dict[str, DisparityErrors]] = field(default_factory=dict)

    def add_depth(self, name: str, pred_depth: np.ndarray, gt_depth: np.ndarray,
                  mask: np.ndarray | None = None) -> dict[str, DepthErrors]:
        result: dict[str, DepthErrors] = {}
        for s in self.settings:
            opts = dict(min_depth=s.min_depth, max_depth=s.max_depth, crop=s.crop, median_scaling=self.median_scaling)
            result[s.key] = depth_errors(pred_depth, gt_depth, **opts)
            if mask is not None:
                result[s.key + "_inliers"] = depth_errors(pred_depth, gt_depth, mask=mask, **opts)
        self.per_image[name] = result
        return result

    def add_disparity(self, name: str, pred_disp: np.ndarray, gt_disp: np.ndarray, focal: float, baseline: float,
                      doffs: float = 0.0, mask: np.ndarray | None = None) -> dict[str, DepthErrors]:
        """Score a disparity prediction: disparity EPE / D1, and depth via ``Z = f b / (d + doffs)``."""
        with np.errstate(invalid="ignore"):
            gt_valid = np.isfinite(gt_disp) & (gt_disp > 0)
        disp = {"all": disparity_errors(pred_disp, np.where(gt_valid, gt_disp, 0), gt_valid)}
        if mask is not None:
            disp["inliers"] = disparity_errors(pred_disp, np.where(gt_valid, gt_disp, 0), gt_valid, mask=mask)
        self.disparity[name] = disp
        gt_depth = disparity_to_depth(np.where(gt_valid, gt_disp, 0), focal, baseline, doffs)
        gt_depth[~gt_valid] = 0.0
        pred_depth = disparity_to_depth(pred_disp, focal, baseline, doffs)
        return self.add_depth(name, pred_depth, gt_depth, mask)

    def summary(self, per_image: bool = False) -> dict:
        out: dict = {"images": len(self.per_image), "median_scaling": self.median_scaling, "depth": {}}
        for s in self.settings:
            for suffix in ("", "_inliers"):
                key = s.key + suffix
                items = [r[key] for r in self.per_image.values() if key in r]
                if items:
                    entry = {"crop": s.crop, "max_depth": s.max_depth, "min_depth": s.min_depth,
                             **mean_depth_errors(items).to_dict()}
                    if suffix:
                        full = sum(r[s.key].pixels for r in self.per_image.values() if key in r)
                        entry["inlier_fraction"] = sum(e.pixels for e in items) / full if full else None
                    out["depth"][key] = entry
        if self.disparity:
            out["disparity"] = {}
            for key in ("all", "inliers"):
                items = [r[key] for r in self.disparity.values() if key in r]
                if items:
                    pooled = pool_disparity_errors(items).to_dict()
                    if key == "inliers":
                        full = sum(r["all"].pixels for r in self.disparity.values() if "inliers" in r)
                        pooled["inlier_fraction"] = pooled["pixels"] / full if full else None
                    out["disparity"][key] = pooled
        if per_image:
            out["per_image"] = {n: {k: e.to_dict() for k, e in r.items()} for n, r in self.per_image.items()}
        return out


__all__ = ["DepthSetting", "DepthTally", "FlowTally", "depth_selection", "prepare_depth", "prepare_disparity",
           "prepare_flow", "prepare_mask"]
