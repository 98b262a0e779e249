"""Augmentation of the network inputs (the losses see the original images).

Photometric: per sample, one random gamma, brightness and (RGB) per-channel colour gain are applied to all four
images of the sample, so the stereo and temporal pairs stay photometrically consistent with each other;
Monodepth's ranges. Geometric (the teacher phase only, whose labels move with the images): a random zoom-and-crop
and a mirrored flow pair (:func:`zoom_augment`), so that a few hundred frames look like more than they are.
Guided (the teacher phase too): the t+1 image pre-warped by a guess of the flow, the label the residual
(:func:`guess_augment`), the input the pipeline's guided flow gives the network.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..losses.warping import in_image_mask, sample_at


@dataclass
class AugmentConfig:
    probability: float = 0.5
    gamma: tuple[float, float] = (0.8, 1.2)
    brightness: tuple[float, float] = (0.5, 2.0)
    colour: tuple[float, float] = (0.8, 1.2)


def _uniform(generator: torch.Generator, n: int, low: float, high: float, *shape: int) -> torch.Tensor:
    return low + (high - low) * torch.rand((n, *shape), generator=generator)


def photometric_augment(images: list[torch.Tensor], generator: torch.Generator,
                        config: AugmentConfig | None = None) -> list[torch.Tensor]:
    """Augmented copies of ``images`` (each (B, C, H, W) in [0, 1]), the same draw for every image."""
    config = config or AugmentConfig()
    batch, channels = images[0].shape[:2]
    apply = (torch.rand(batch, generator=generator) < config.probability).float().view(batch, 1, 1, 1)
    gamma = _uniform(generator, batch, *config.gamma, 1, 1, 1)
    gain = _uniform(generator, batch, *config.brightness, 1, 1, 1)
    if channels == 3:
        gain = gain * _uniform(generator, batch, *config.colour, 3, 1, 1)
    device = images[0].device
    gamma = (apply * gamma + (1 - apply)).to(device)
    gain = (apply * gain + (1 - apply)).to(device)
    return [(image.clamp_min(1e-6) ** gamma * gain).clamp(0.0, 1.0) for image in images]


@dataclass
class ZoomConfig:
    """Random zoom-and-crop of the teacher phase: each sample is magnified by a factor in ``zoom`` about a random
    point (as a longer lens would see it), flow and disparity labels scale with it; ``flip``: the probability
    of mirroring a sample's flow pair (its flow label mirrored, u negated; the disparity input is left as it is,
    since a mirrored stereo pair would need the right image's disparity)."""

    zoom: tuple[float, float] = (1.0, 1.5)
    flip: float = 0.5


def _zoom_grids(batch: int, zoom: torch.Tensor, centre: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``grid_sample`` grids (B, H, W, 2) that read the window of 1/zoom of the image around ``centre``."""
    ys = torch.linspace(-1.0, 1.0, height)
    xs = torch.linspace(-1.0, 1.0, width)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    base = torch.stack((grid_x, grid_y), dim=-1)[None]  # (1, H, W, 2) in [-1, 1], align_corners=True
    return base / zoom.view(batch, 1, 1, 1) + centre.view(batch, 1, 1, 2)


def zoom_augment(flow_inputs: torch.Tensor, disparity_inputs: torch.Tensor, labels: dict[str, torch.Tensor],
                 generator: torch.Generator, config: ZoomConfig | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """Zoomed (and partly mirrored) copies of the first-``B`` network inputs of the teacher phase and their
    ``teacher_*`` labels (see :class:`ZoomConfig`). ``flow_inputs`` (B, 2C, H, W), ``disparity_inputs``
    (B, C or 2C, H, W); the labels (B, 2 or 1, H, W) in pixels, with their ``*_valid`` masks."""
    import torch.nn.functional as F

    config = config or ZoomConfig()
    batch, _, height, width = flow_inputs.shape
    zoom = _uniform(generator, batch, *config.zoom)
    # the window stays inside the image: its centre within 1 - 1/zoom of the middle (normalised units)
    reach = 1.0 - 1.0 / zoom
    centre = (torch.rand(batch, 2, generator=generator) * 2 - 1) * reach[:, None]
    grid = _zoom_grids(batch, zoom, centre, height, width).to(flow_inputs.device)

    def resample(x: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
        return F.grid_sample(x, grid, mode=mode, padding_mode="border", align_corners=True)

    scale = zoom.view(batch, 1, 1, 1).to(flow_inputs.device)
    flows, disparities = resample(flow_inputs), resample(disparity_inputs)
    out = dict(labels)
    for key in ("teacher_flow", "teacher_disparity"):
        valid = resample(labels[f"{key}_valid"])
        out[key] = resample(labels[key] * labels[f"{key}_valid"]) / valid.clamp_min(1e-6) * scale
        out[f"{key}_valid"] = (valid > 0.999).float()  # only labels whose whole neighbourhood was labelled
    flip = (torch.rand(batch, generator=generator) < config.flip).view(batch, 1, 1, 1).to(flow_inputs.device)
    flows = torch.where(flip, flows.flip(-1), flows)
    mirrored = out["teacher_flow"].flip(-1) * torch.tensor([-1.0, 1.0], device=flows.device).view(1, 2, 1, 1)
    out["teacher_flow"] = torch.where(flip, mirrored, out["teacher_flow"])
    out["teacher_flow_valid"] = torch.where(flip, out["teacher_flow_valid"].flip(-1), out["teacher_flow_valid"])
    return flows, disparities, out


@dataclass
class GuessConfig:
    """Guided flow inputs of the teacher phase, as the pipeline's guided flow sees them
    (:class:`egomotion.frontends.learned.LearnedFrontend` with a motion prior): with probability ``fraction`` a
    sample's t+1 image is pre-warped by a guess of its flow and its flow label becomes the residual the network
    must then measure. The guess is the sample's own label, holes filled, scaled by a factor in ``scale`` (a
    constant-velocity guess of a car that sped up or braked) and shifted by up to ``shift_px`` horizontally and a
    third of that vertically (a turn that changed), px of the network's input."""

    fraction: float = 0.5
    scale: tuple[float, float] = (0.7, 1.3)
    shift_px: float = 3.0


def _filled(label: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``label`` (B, 2, H, W) with its holes (``valid`` 0) filled by the mean of the valid labels around them,
    in growing boxes; what no box reaches stays 0."""
    import torch.nn.functional as F

    filled, known = label * valid, valid
    for box in (5, 17, 65):
        weight = F.avg_pool2d(valid, box, stride=1, padding=box // 2, count_include_pad=False)
        mean = F.avg_pool2d(label * valid, box, stride=1, padding=box // 2, count_include_pad=False)
        fill = (known < 0.5) & (weight > 0)
        filled = torch.where(fill, mean / weight.clamp_min(1e-6), filled)
        known = torch.where(fill, torch.ones_like(known), known)
    return filled


def guess_augment(flow_inputs: torch.Tensor, labels: dict[str, torch.Tensor], generator: torch.Generator,
                  config: GuessConfig | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Guided copies of the teacher phase's first-``B`` flow inputs (B, 2C, H, W: t then t+1) and their flow
    labels (see :class:`GuessConfig`). A guided sample's t+1 image is read at ``x + G(x)``; its label becomes the
    residual ``r`` with ``r + G(x + r) = L(x)`` (two fixed-point steps from ``L - G``), valid where ``L`` was and
    ``x + r`` stays in the image: the flow the network's output is composed with ``G`` to give."""
    config = config or GuessConfig()
    batch, channels = flow_inputs.shape[:2]
    device = flow_inputs.device
    chosen = (torch.rand(batch, generator=generator) < config.fraction).to(device)
    if not bool(chosen.any()):
        return flow_inputs, labels
    label, valid = labels["teacher_flow"], labels["teacher_flow_valid"]
    scale = _uniform(generator, batch, *config.scale, 1, 1, 1).to(device)
    shift = torch.cat((_uniform(generator, batch, -config.shift_px, config.shift_px, 1, 1, 1),
                       _uniform(generator, batch, -config.shift_px / 3, config.shift_px / 3, 1, 1, 1)), dim=1)
    guess = _filled(label, valid) * scale + shift.to(device)
    half = channels // 2
    warped = sample_at(flow_inputs[:, half:], guess)
    residual = label - guess
    for _ in range(2):
        residual = label - sample_at(guess, residual)
    pick = chosen.view(batch, 1, 1, 1)
    out = dict(labels)
    out["teacher_flow"] = torch.where(pick, residual, label)
    out["teacher_flow_valid"] = torch.where(pick, valid * in_image_mask(residual).to(valid.dtype), valid)
    inputs = torch.cat((flow_inputs[:, :half], torch.where(pick, warped, flow_inputs[:, half:])), dim=1)
    return inputs, out
