"""Label-free pseudo-labels from the classical front end, for the trainer's warm start (``--teacher``).

For every training pair ``(t0, t1)`` the classical estimator (SGBM disparity, DIS flow) runs at the training size
exactly as ``egomotion run`` does: a first step gives the pair's motion, then the front end runs again guided by
that motion (the estimator's motion prior, the most accurate flow it makes). What it keeps: the flow ``t0 -> t1``
where the forward-backward check passed, and the left disparity at ``t0`` where SGBM's checks passed; a left-only
sequence (``StereoSource.stereo`` False) gets unguided DIS flow and no disparity label; a synthetic street
(:mod:`egomotion.train.synthetic_sources`) its exact flow and disparity instead. No ground truth of a real clip is
read. The networks are then pulled towards these labels with a masked robust loss (:func:`teacher_loss`) beside,
or before, the paper's photometric losses: a small network on two CPU cores learns flow from the teacher in minutes
where the photometric loss alone left it near zero flow (docs/training.md).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from ..guide import PairGuide
from .dataset import Pair
from .sources import StereoSource

log = logging.getLogger(__name__)


class LabellingCancelled(Exception):
    """:func:`compute_teacher_labels`' cancel check answered True: no labels were made (nothing was trained)."""


@dataclass
class TeacherLabels:
    """Pseudo-labels of one dataset's pairs at the training size (float16 maps, bool masks).

    ``flow[k]`` (H, W, 2) and ``flow_valid[k]`` (H, W) belong to pair ``k``; ``disparity[k]`` / ``disparity_valid[k]``
    (H, W) to that pair's first left image.
    """

    flow: list[np.ndarray]
    flow_valid: list[np.ndarray]
    disparity: list[np.ndarray]
    disparity_valid: list[np.ndarray]

    def item(self, k: int) -> dict[str, torch.Tensor]:
        """Pair ``k``'s labels as tensors: ``teacher_flow`` (2, H, W), ``teacher_flow_valid`` (1, H, W), and the
        same for the disparity (1, H, W)."""
        return {
            "teacher_flow": torch.from_numpy(self.flow[k]).float().permute(2, 0, 1),
            "teacher_flow_valid": torch.from_numpy(self.flow_valid[k])[None].float(),
            "teacher_disparity": torch.from_numpy(self.disparity[k])[None].float(),
            "teacher_disparity_valid": torch.from_numpy(self.disparity_valid[k])[None].float(),
        }

    def coverage(self) -> dict[str, float]:
        """The fraction of pixels with a label (a teacher that labels almost nothing is worth a warning)."""
        return {"flow": float(np.mean([v.mean() for v in self.flow_valid])),
                "disparity": float(np.mean([v.mean() for v in self.disparity_valid]))}


def compute_teacher_labels(sources: list[StereoSource], pairs: list[Pair], size: tuple[int, int],
                           cancelled: Callable[[], bool] | None = None) -> TeacherLabels:
    """Run the classical estimator on every pair (see the module docstring); about 50 ms a pair at 448x128.
    ``cancelled()``, asked before each pair, ends it with :class:`LabellingCancelled` when True: labelling a
    service job's sequence takes a minute, too long for a cancel to wait on."""
    from ..estimator import Estimator, EstimatorConfig
    from ..frontends.classical import ClassicalFrontend

    # labels at the training size itself, however wide (not at a front end's working size)
    estimator = Estimator(ClassicalFrontend(maps_at_working_size=False), EstimatorConfig(size=tuple(size)))
    started = time.perf_counter()
    labels = TeacherLabels([], [], [], [])
    images: dict[str, np.ndarray] = {}

    def image(source: StereoSource, path) -> np.ndarray:
        key = source.key(path)
        if key not in images:
            images[key] = source.read(path)
        return images[key]

    for pair in pairs:
        if cancelled is not None and cancelled():
            raise LabellingCancelled(f"labelling cancelled after {len(labels.flow)} of {len(pairs)} pairs")
        source = sources[pair.source]
        if source.exact_labels is not None:
            _add_exact(labels, source.exact_labels.labels(pair.i0, pair.i1), size)
            continue
        if not source.stereo:
            _add_flow_only(labels, estimator.frontend, image(source, source.left[pair.i0]),
                           image(source, source.left[pair.i1]), size)
            continue
        left0, right0 = image(source, source.left[pair.i0]), image(source, source.right[pair.i0])
        left1 = image(source, source.left[pair.i1])
        motion = estimator.step(left0, right0, left1, source.camera)
        prior = motion.pose if motion.ok else None
        out = estimator.measure(left0, right0, left1, source.camera, guide=PairGuide(prior=prior)).output
        flow_valid = np.isfinite(out.flow).all(axis=2)
        if out.flow_valid is not None:
            flow_valid &= out.flow_valid
        disparity_valid = np.isfinite(out.disparity) & (out.disparity > 0)
        if out.disparity_valid is not None:
            disparity_valid &= out.disparity_valid
        labels.flow.append(np.where(flow_valid[..., None], out.flow, 0).astype(np.float16))
        labels.flow_valid.append(flow_valid)
        labels.disparity.append(np.where(disparity_valid, out.disparity, 0).astype(np.float16))
        labels.disparity_valid.append(disparity_valid)
    log.info("teacher labels for %d pairs in %.1f s, coverage %s", len(pairs), time.perf_counter() - started,
             labels.coverage())
    return labels


def _add_exact(labels: TeacherLabels, exact: tuple[np.ndarray, ...], size: tuple[int, int]) -> None:
    """A synthetic pair's exact labels (``flow, flow_valid, disparity, disparity_valid``), rendered at ``size``."""
    flow, flow_valid, disparity, disparity_valid = exact
    if (flow.shape[1], flow.shape[0]) != tuple(size):
        raise ValueError(f"exact labels of {flow.shape[1]}x{flow.shape[0]} for a training size of {size[0]}x{size[1]}")
    labels.flow.append(np.where(flow_valid[..., None], flow, 0).astype(np.float16))
    labels.flow_valid.append(flow_valid.astype(bool))
    labels.disparity.append(np.where(disparity_valid, disparity, 0).astype(np.float16))
    labels.disparity_valid.append(disparity_valid.astype(bool))


def _add_flow_only(labels: TeacherLabels, frontend, left0: np.ndarray, left1: np.ndarray,
                   size: tuple[int, int]) -> None:
    """A left-only pair's labels: DIS flow with its forward-backward check, unguided (no disparity to guide it
    with), and no disparity label."""
    from ..images import to_gray

    grey = [_resized(to_gray(im), size) for im in (left0, left1)]
    flow, valid = frontend.flow(grey[0], grey[1])
    valid = valid & np.isfinite(flow).all(axis=2)
    labels.flow.append(np.where(valid[..., None], flow, 0).astype(np.float16))
    labels.flow_valid.append(valid)
    labels.disparity.append(np.zeros(valid.shape, np.float16))
    labels.disparity_valid.append(np.zeros(valid.shape, bool))


def _resized(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    if (image.shape[1], image.shape[0]) == tuple(size):
        return image
    return cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA)


def _pooled(label: torch.Tensor, valid: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A label and its mask on a coarser grid: the mean of the valid labels under each cell, valid where any was."""
    if label.shape[-2:] == (height, width):
        return label, valid
    weight = F.adaptive_avg_pool2d(valid, (height, width))
    mean = F.adaptive_avg_pool2d(label * valid, (height, width)) / weight.clamp_min(1e-6)
    return mean, (weight > 0.5).float()


def teacher_loss(flows: list[torch.Tensor], disparities: list[torch.Tensor], batch: dict[str, torch.Tensor],
                 scale_weights: tuple[float, ...], eps: float = 1e-3) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Masked robust distance of the networks' predictions to the teacher's labels, over the scales.

    ``flows`` / ``disparities``: the networks' outputs (finest first, values in full-resolution pixels) whose first
    ``B`` rows are the batch's ``t0 -> t1`` left flow and ``t0`` disparity (the base loss's input order). Flow:
    the Charbonnier of the end-point error; disparity: of the left channel's error. Returns ``(loss, scalars)``.
    """
    flow_label, flow_valid = batch["teacher_flow"], batch["teacher_flow_valid"]
    disp_label, disp_valid = batch["teacher_disparity"], batch["teacher_disparity_valid"]
    n = flow_label.shape[0]
    total = flows[0].new_zeros(())
    scalars: dict[str, torch.Tensor] = {}
    for s, (flow, disp, weight) in enumerate(zip(flows, disparities, scale_weights)):
        height, width = flow.shape[-2:]
        target, valid = _pooled(flow_label, flow_valid, height, width)
        epe = torch.sqrt(((flow[:n] - target) ** 2).sum(dim=1, keepdim=True) + eps ** 2)
        flow_term = (epe * valid).sum() / valid.sum().clamp_min(1.0)
        target, valid = _pooled(disp_label, disp_valid, height, width)
        err = torch.sqrt((disp[:n, :1] - target) ** 2 + eps ** 2)
        disp_term = (err * valid).sum() / valid.sum().clamp_min(1.0)
        total = total + weight * (flow_term + disp_term)
        if s == 0:
            scalars.update({"teacher_flow_epe": flow_term.detach(), "teacher_disparity_error": disp_term.detach()})
    return total, scalars
