"""The paper's refinement losses (Refinement Loss, Differentiability of RANSAC).

Per training sample, on the left camera between t0 and t1:

1. RANSAC on the networks' own flow ``F_{0->1}`` and left disparity ``D_0`` (detached: the selection is
   not learned) gives the inlier mask.
2. ``refit_motion`` on the inliers gives ``(v, w)``, differentiable w.r.t. flow and disparity with the
   mask fixed: the gradient path "through the RANSAC refit".
3. Flow from disparity and pose, ``F' = flow_from_disparity(D_0, v, w)``, gets a photometric loss on the
   temporal pair (L0 vs L1 warped by ``F'``): it supervises the disparity network directly and the flow
   network through ``(v, w)``.
4. Disparity from flow and pose, ``D' = disparity_from_flow(F_{0->1}, v, w)``, gets a photometric loss on
   the stereo pair (L0 vs R0 warped by ``-D'``): it supervises the flow network directly and the disparity
   network through ``(v, w)``.

Both are masked by the inlier mask (and the out-of-image mask of their warp). ``detach_refit=True`` cuts
the path through ``(v, w)`` (used by the tests to show that gradient exists).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from ..camera import Camera
from ..geometry import (RansacConfig, disparity_from_flow, flow_from_disparity, ransac_motion_field,
                        refit_motion)
from .photometric import appearance
from .unsupervised import LossConfig, masked_mean
from .warping import disparity_displacement, in_image_mask, sample_at

MIN_INLIERS = 50  # fewer inliers than this: no refinement for that sample (the pose would be noise)


@dataclass
class RefinementOutput:
    """Refinement losses and what produced them (for logging and TensorBoard)."""

    flow_loss: torch.Tensor  # photometric loss of flow-from-disparity on the temporal pair
    disparity_loss: torch.Tensor  # photometric loss of disparity-from-flow on the stereo pair
    inlier_mask: torch.Tensor  # (B, 1, H, W) bool
    v: torch.Tensor  # (B, 3) refit translation
    w: torch.Tensor  # (B, 3) refit rotation
    ok: torch.Tensor  # (B,) bool: RANSAC succeeded with enough inliers
    flow_from_disparity: torch.Tensor  # (B, 2, H, W), detached
    disparity_from_flow: torch.Tensor  # (B, 1, H, W), detached

    @property
    def inlier_fraction(self) -> float:
        return float(self.inlier_mask.float().mean())


def camera_from_row(row: torch.Tensor, height: int, width: int) -> Camera:
    """A ``Camera`` from an intrinsics row ``[fx, fy, cx, cy, baseline]`` at ``width`` x ``height``."""
    fx, fy, cx, cy, b = (float(v) for v in row.detach().cpu())
    return Camera(fx, fy, cx, cy, b, width, height)


def sample_seed(key: tuple[int, ...] | None, sample: int) -> int | None:
    """The RANSAC seed of one sample: drawn from ``(*key, sample)``, e.g. ``(seed, step, rank)``, so each step
    and sample gets its own subsample and triples, reproducibly; ``None`` keys give ``None`` (nondeterministic)."""
    if key is None:
        return None
    return int(np.random.SeedSequence([*key, sample]).generate_state(1)[0])


def ransac_inliers(flow: torch.Tensor, disparity: torch.Tensor, intrinsics: torch.Tensor,
                   config: RansacConfig, min_inliers: int = MIN_INLIERS,
                   seed_key: tuple[int, ...] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Inlier masks (B, 1, H, W) bool and success flags (B,) from RANSAC on detached predictions.

    ``seed_key``: each sample's RANSAC seed comes from it and the sample's position (:func:`sample_seed`);
    None keeps ``config.seed`` for every sample."""
    batch, _, height, width = flow.shape
    flow_cpu = flow.detach().float().cpu()
    disp_cpu = disparity.detach().float().cpu()
    valid = (in_image_mask(flow_cpu) > 0)[:, 0] & (disp_cpu[:, 0] > 0)
    masks = torch.zeros(batch, 1, height, width, dtype=torch.bool)
    ok = torch.zeros(batch, dtype=torch.bool)
    for b in range(batch):
        sample_config = config if seed_key is None else replace(config, seed=sample_seed(seed_key, b))
        result = ransac_motion_field(flow_cpu[b].numpy(), disp_cpu[b, 0].numpy(),
                                     camera_from_row(intrinsics[b], height, width), valid=valid[b].numpy(),
                                     config=sample_config)
        if result.ok and int(result.num_inliers) >= min_inliers:
            masks[b, 0] = torch.from_numpy(result.inlier_mask)
            ok[b] = True
    return masks.to(flow.device), ok.to(flow.device)


def refinement_loss(left0: torch.Tensor, right0: torch.Tensor, left1: torch.Tensor, flow: torch.Tensor,
                    disparity: torch.Tensor, intrinsics: torch.Tensor, ransac: RansacConfig,
                    config: LossConfig, detach_refit: bool = False,
                    seed_key: tuple[int, ...] | None = None) -> RefinementOutput:
    """The two refinement losses for flow ``F_{0->1,l}`` (B, 2, H, W) and disparity ``D_{l,0}`` (B, 1, H, W).

    Images are (B, C, H, W) in [0, 1]; ``intrinsics`` (B, 5) ``[fx, fy, cx, cy, baseline]`` at H x W.
    Samples where RANSAC fails contribute nothing (their mask is empty). ``seed_key``: see
    :func:`ransac_inliers` (the trainer passes ``(seed, step, rank)``).
    """
    inliers, ok = ransac_inliers(flow, disparity, intrinsics, ransac, seed_key=seed_key)
    # The geometry runs in float32 even under autocast: the 6x6 solve and the motion field need it.
    with torch.autocast(device_type=flow.device.type, enabled=False):
        flow32, disp32, k = flow.float(), disparity.float(), intrinsics.float()
        v, w = refit_motion(flow32, disp32, inliers, k)
        keep = ok.view(-1, 1).to(v.dtype)
        v, w = v * keep, w * keep  # failed samples: zero motion, and their mask is empty anyway
        if detach_refit:
            v, w = v.detach(), w.detach()
        rigid_flow = flow_from_disparity(disp32, v, w, k)
        rigid_disp = disparity_from_flow(flow32, v, w, k).clamp_min(0.0)

    mask = inliers.to(left0.dtype)
    # Flow from disparity + pose, on the temporal pair.
    warped1 = sample_at(left1, rigid_flow.to(left1.dtype))
    m_flow = mask * in_image_mask(rigid_flow)
    flow_loss = masked_mean(appearance(left0, warped1, config.alpha, config.eps, config.ssim_window), m_flow)
    # Disparity from flow + pose, on the stereo pair.
    stereo = disparity_displacement(rigid_disp.to(left0.dtype), "left")
    warped_r = sample_at(right0, stereo)
    m_disp = mask * in_image_mask(stereo)
    disp_loss = masked_mean(appearance(left0, warped_r, config.alpha, config.eps, config.ssim_window), m_disp)
    return RefinementOutput(flow_loss, disp_loss, inliers, v.detach(), w.detach(), ok,
                            rigid_flow.detach(), rigid_disp.detach())
