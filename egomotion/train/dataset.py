"""Random (t0, t1) stereo pairs for the unsupervised trainer.

Each item is two rectified stereo pairs of one sequence, ``t1 = t0 + gap`` (``1 <= gap <= max_gap``),
in both time orders (the loss is symmetric in time but the RANSAC refinement runs on ``t0 -> t1``), resized
to the training size, with the camera's intrinsics at that size. Batches are drawn by
:class:`EpochBatchSampler`: a fresh permutation each epoch from ``(seed, epoch)``, split over DDP ranks, so
the order is reproducible and a resumed run continues where it stopped.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from ..images import to_gray
from .sources import StereoSource

RESIZE_MODES = {"area": cv2.INTER_AREA, "bilinear": cv2.INTER_LINEAR}


@dataclass(frozen=True)
class Pair:
    source: int
    i0: int  # positions in the source's frame list
    i1: int


def build_pairs(sources: list[StereoSource], max_gap: int = 1, exclusions: set[tuple[str, int]] | None = None,
                exclude_radius: int = 0, both_directions: bool = True) -> list[Pair]:
    """Every usable (t0, t1) of every source (gaps up to ``max_gap`` or the source's own ``max_gap``, both time
    orders unless the source has labels one way only); a pair is dropped if either frame is within
    ``exclude_radius`` frames of an excluded ``(sequence, frame)``."""
    if max_gap < 1:
        raise ValueError(f"max_gap must be >= 1, got {max_gap}")
    exclusions = exclusions or set()
    pairs = []
    for s, source in enumerate(sources):
        banned = {f + d for (name, f) in exclusions if name == source.name
                  for d in range(-exclude_radius, exclude_radius + 1)}
        for i0 in range(len(source)):
            for gap in range(1, min(max_gap, source.max_gap or max_gap) + 1):
                i1 = i0 + gap
                if i1 >= len(source) or source.frames[i0] in banned or source.frames[i1] in banned:
                    continue
                if source.frames[i1] - source.frames[i0] != gap:
                    continue  # a hole in the frame numbering: not a gap-frame step
                pairs.append(Pair(s, i0, i1))
                if both_directions and source.both_directions:
                    pairs.append(Pair(s, i1, i0))
    return pairs


class StereoPairDataset(Dataset):
    """Items: ``left0, right0, left1, right1`` (C, H, W) float32 in [0, 1], ``intrinsics`` (5,)
    ``[fx, fy, cx, cy, baseline]`` at the training size, and ``index`` (source, frame0, frame1).

    ``channels``: 3 (grey images replicated) or 1 (RGB converted to grey). ``resize``: ``"area"`` (the
    estimator's own resize when shrinking, so training sees what inference sees) or ``"bilinear"``
    (the paper's). Decoded, resized images are cached in memory up to ``cache_bytes`` (per process).
    With ``teacher`` (:class:`~egomotion.train.teacher.TeacherLabels` of ``pairs``) each item also has the
    classical front end's pseudo-labels (``teacher_flow``, ``teacher_flow_valid``, ``teacher_disparity``,
    ``teacher_disparity_valid``).
    """

    def __init__(self, sources: list[StereoSource], pairs: list[Pair], size: tuple[int, int] = (448, 128),
                 channels: int = 3, resize: str = "area", cache_bytes: int = 2 << 30, teacher=None) -> None:
        if not pairs:
            raise ValueError("no training pairs: every sequence is too short or excluded")
        if resize not in RESIZE_MODES:
            raise ValueError(f"resize must be one of {sorted(RESIZE_MODES)}, got {resize!r}")
        self.sources, self.pairs, self.size, self.channels = sources, pairs, tuple(size), channels
        self.interpolation = RESIZE_MODES[resize]
        self.cache_bytes = cache_bytes
        self.teacher = teacher  # TeacherLabels of these pairs (egomotion.train.teacher), or None
        self._cache: dict[str, np.ndarray] = {}
        self._cached = 0
        width, height = self.size
        self._intrinsics = []
        for source in sources:
            cam = source.camera.scaled(width, height)
            self._intrinsics.append(torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline], dtype=torch.float32))

    def __len__(self) -> int:
        return len(self.pairs)

    def _image(self, source: StereoSource, path) -> np.ndarray:
        key = source.key(path)
        image = self._cache.get(key)
        if image is not None:
            return image
        image = source.read(path)
        if self.channels == 1:
            image = to_gray(image)
        width, height = self.size
        if (image.shape[1], image.shape[0]) != (width, height):
            image = cv2.resize(image, (width, height), interpolation=self.interpolation)
        if self.channels == 3 and image.ndim == 2:
            image = np.repeat(image[:, :, None], 3, axis=2)
        if image.ndim == 2:
            image = image[:, :, None]
        image = np.ascontiguousarray(image.transpose(2, 0, 1))
        if self._cached + image.nbytes <= self.cache_bytes:
            self._cache[key] = image
            self._cached += image.nbytes
        return image

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        pair = self.pairs[k]
        source = self.sources[pair.source]

        def tensor(path) -> torch.Tensor:
            return torch.from_numpy(self._image(source, path)).float().div_(255.0)

        item = {
            "left0": tensor(source.left[pair.i0]), "right0": tensor(source.right[pair.i0]),
            "left1": tensor(source.left[pair.i1]), "right1": tensor(source.right[pair.i1]),
            "intrinsics": self._intrinsics[pair.source].clone(),
            "index": torch.tensor([pair.source, source.frames[pair.i0], source.frames[pair.i1]]),
        }
        if self.teacher is not None:
            item.update(self.teacher.item(k))
        return item


class EpochBatchSampler(Sampler[list[int]]):
    """Batches of ``batch_size`` indices for steps ``start_step .. total_steps - 1`` on one rank.

    Step ``s`` is batch ``s % steps_per_epoch`` of epoch ``s // steps_per_epoch``; each epoch permutes the
    dataset with ``seed + epoch`` and deals consecutive slices to the ranks. Datasets smaller than one
    global batch repeat within the epoch.
    """

    def __init__(self, size: int, batch_size: int, total_steps: int, start_step: int = 0, seed: int = 0,
                 rank: int = 0, world_size: int = 1) -> None:
        self.size, self.batch_size, self.total_steps = size, batch_size, total_steps
        self.start_step, self.seed, self.rank, self.world = start_step, seed, rank, world_size
        self.steps_per_epoch = steps_per_epoch(size, batch_size, world_size)

    def _epoch_order(self, epoch: int) -> torch.Tensor:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        need = self.steps_per_epoch * self.batch_size * self.world
        reps = math.ceil(need / self.size)
        return torch.cat([torch.randperm(self.size, generator=generator) for _ in range(reps)])[:need]

    def __len__(self) -> int:
        return max(0, self.total_steps - self.start_step)

    def __iter__(self) -> Iterator[list[int]]:
        epoch, order = -1, None
        for step in range(self.start_step, self.total_steps):
            if step // self.steps_per_epoch != epoch:
                epoch = step // self.steps_per_epoch
                order = self._epoch_order(epoch)
            first = ((step % self.steps_per_epoch) * self.world + self.rank) * self.batch_size
            yield order[first:first + self.batch_size].tolist()


def steps_per_epoch(size: int, batch_size: int, world_size: int = 1) -> int:
    """Optimizer steps in one pass over ``size`` pairs (at least 1)."""
    return max(1, size // (batch_size * world_size))
