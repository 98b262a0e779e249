"""The paper's base loss (Total Loss, eq. base_loss): 4 flows + 4 disparities, multi-scale.

For every warp ``W_{i->j}`` on every scale:

    L = mean_M[ appearance(I_i, I_j(W)) + lambda1 * consistency(W_ij, W_ji) ] + lambda2 * smoothness(W_ij)

with ``M`` the out-of-image mask. The warps of one training sample (two stereo pairs at t0, t1):
flows ``F_{0->1}``, ``F_{1->0}`` for the left and the right camera, and disparities ``l->r`` and
``r->l`` at t0 and t1.

Masked means (sum of masked loss / number of unmasked pixels) replace the paper's plain sums, so the
weights do not depend on the image size or batch.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from ..config_dict import DictConfig
from .photometric import appearance
from .regularizers import consistency, edge_aware_smoothness
from .warping import disparity_displacement, in_image_mask, sample_at


@dataclass
class LossConfig(DictConfig):
    """Loss weights; the defaults and why:

    ``alpha = 0.15``: the Charbonnier photometric weight; SSIM gets ``1 - alpha = 0.85``, Monodepth's
    weighting (SSIM is robust to exposure differences between the cameras and frames).
    ``lambda1 = 0.01``: consistency is in pixels (~1 px errors) and appearance in intensity (~0.1):
    0.01 lets consistency shape occluded and textureless areas without fighting the photometric term early on.
    ``lambda2 = 0.05``: edge-aware smoothness of the warp in pixels per pixel of its grid; large enough
    to fill textureless road and sky, small enough not to flatten depth edges (tuned on the KITTI extracts).
    ``eps``: the Charbonnier epsilon. ``ssim_window``: 3, Monodepth's 3x3 SSIM.
    ``scale_weights``: full resolution, stride 8, stride 16.
    ``refine_flow_weight``, ``refine_disparity_weight``: the two refinement losses (flow from disparity
    on the temporal pair, disparity from flow on the stereo pair).
    """

    alpha: float = 0.15
    lambda1: float = 0.01
    lambda2: float = 0.05
    eps: float = 1e-3
    ssim_window: int = 3
    scale_weights: tuple[float, ...] = (1.0, 0.5, 0.25)
    refine_flow_weight: float = 1.0
    refine_disparity_weight: float = 1.0


@dataclass
class StereoPairs:
    """Two rectified stereo pairs, (B, C, H, W) float in [0, 1]: left/right at t0 and t1."""

    left0: torch.Tensor
    right0: torch.Tensor
    left1: torch.Tensor
    right1: torch.Tensor

    def flow_inputs(self) -> torch.Tensor:
        """(4B, 2C, H, W): (L0,L1), (L1,L0), (R0,R1), (R1,R0), the four flows of the base loss."""
        a = torch.cat((self.left0, self.left1, self.right0, self.right1))
        b = torch.cat((self.left1, self.left0, self.right1, self.right0))
        return torch.cat((a, b), dim=1)

    def disparity_inputs(self, stereo: bool = False) -> torch.Tensor:
        """(2B, C, H, W): the left images at t0 and t1; ``stereo``: (2B, 2C, H, W), each left image with its
        right image stacked on the channels (a ``disparity_input="stereo"`` network)."""
        if stereo:
            return torch.cat((torch.cat((self.left0, self.right0), dim=1), torch.cat((self.left1, self.right1), dim=1)))
        return torch.cat((self.left0, self.left1))


@dataclass
class WarpTerms:
    """Masked means of one group of warps on one scale, plus the per-pixel maps of the finest scale."""

    appearance: torch.Tensor
    consistency: torch.Tensor
    smoothness: torch.Tensor
    mask_fraction: torch.Tensor
    maps: dict[str, torch.Tensor] = field(default_factory=dict)


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``sum(mask * values) / sum(mask)`` (0 when the mask is empty)."""
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def resize_to(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Area-average an image down to a prediction's grid (identity at full size)."""
    if image.shape[-2:] == (height, width):
        return image
    return F.interpolate(image, size=(height, width), mode="area")


def warp_terms(target: torch.Tensor, source: torch.Tensor, forward: torch.Tensor, backward: torch.Tensor,
               config: LossConfig, keep_maps: bool = False) -> WarpTerms:
    """The loss terms of the warps ``forward`` (target -> source) with their inverses ``backward``.

    All displacements are in pixels of their own grid; images are resized to that grid.
    """
    height, width = forward.shape[-2:]
    target, source = resize_to(target, height, width), resize_to(source, height, width)
    warped = sample_at(source, forward)
    mask = in_image_mask(forward)
    app = appearance(target, warped, config.alpha, config.eps, config.ssim_window)
    cons = consistency(forward, backward, config.eps)
    smooth = edge_aware_smoothness(forward, target, config.eps).mean()
    maps = {"appearance": app.detach(), "mask": mask, "warped": warped.detach()} if keep_maps else {}
    return WarpTerms(masked_mean(app, mask), masked_mean(cons, mask), smooth, mask.mean(), maps)


def _swap_halves(x: torch.Tensor, groups: int) -> torch.Tensor:
    """Reorder the batch so each warp meets its inverse: groups (a, b, c, d) -> (b, a, d, c)."""
    parts = list(x.chunk(groups))
    return torch.cat([parts[i ^ 1] for i in range(groups)])


def base_loss(pairs: StereoPairs, flows: list[torch.Tensor], disparities: list[torch.Tensor],
              config: LossConfig, keep_maps: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor],
                                                                      dict[str, torch.Tensor]]:
    """Eq. (base_loss) over all scales.

    ``flows``: the flow network's outputs for ``pairs.flow_inputs()`` (each (4B, 2, h, w), full-res pixels);
    ``disparities``: the disparity network's outputs for ``pairs.disparity_inputs()`` (each (2B, 2, h, w)).
    Returns ``(loss, scalars, maps)``; ``scalars["photometric"]`` is the full-resolution appearance loss
    averaged over the flow and disparity warps (what training should drive down).
    """
    if len(flows) != len(disparities) or len(flows) > len(config.scale_weights):
        raise ValueError(f"{len(flows)} flow and {len(disparities)} disparity scales for "
                         f"{len(config.scale_weights)} scale weights")
    full_w = pairs.left0.shape[-1]
    flow_targets = torch.cat((pairs.left0, pairs.left1, pairs.right0, pairs.right1))
    flow_sources = torch.cat((pairs.left1, pairs.left0, pairs.right1, pairs.right0))
    disp_targets = torch.cat((pairs.left0, pairs.left1, pairs.right0, pairs.right1))
    disp_sources = torch.cat((pairs.right0, pairs.right1, pairs.left0, pairs.left1))

    total = flows[0].new_zeros(())
    scalars: dict[str, torch.Tensor] = {}
    maps: dict[str, torch.Tensor] = {}
    for s, (flow, disp, weight) in enumerate(zip(flows, disparities, config.scale_weights)):
        grid = full_w / flow.shape[-1]  # stride of this scale: pixels of the full image per grid pixel
        flow = flow / grid
        disp = disp / grid
        left = disparity_displacement(disp[:, :1], "left")  # (-d_l, 0) at t0, t1
        right = disparity_displacement(disp[:, 1:], "right")  # (+d_r, 0) at t0, t1
        disp_forward = torch.cat((left, right))
        disp_backward = torch.cat((right, left))
        finest = s == 0
        f = warp_terms(flow_targets, flow_sources, flow, _swap_halves(flow, 4), config, keep_maps and finest)
        d = warp_terms(disp_targets, disp_sources, disp_forward, disp_backward, config, keep_maps and finest)
        scale_loss = (f.appearance + d.appearance + config.lambda1 * (f.consistency + d.consistency)
                      + config.lambda2 * (f.smoothness + d.smoothness))
        total = total + weight * scale_loss
        if finest:
            scalars.update({
                "photometric": 0.5 * (f.appearance + d.appearance).detach(),
                "photometric_flow": f.appearance.detach(),
                "photometric_disparity": d.appearance.detach(),
                "consistency_flow": f.consistency.detach(),
                "consistency_disparity": d.consistency.detach(),
                "smoothness_flow": f.smoothness.detach(),
                "smoothness_disparity": d.smoothness.detach(),
                "in_image_flow": f.mask_fraction.detach(),
            })
            maps.update({f"flow_{k}": v for k, v in f.maps.items()})
            maps.update({f"disparity_{k}": v for k, v in d.maps.items()})
    scalars["base_loss"] = total.detach()
    return total, scalars, maps
