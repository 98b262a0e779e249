"""Synthetic streets as training sources, with their exact flow and disparity as labels.

The renderer of :mod:`egomotion.data.synthetic` gives every frame its exact flow towards the next frame and its
exact disparity. Mixed into the pseudo-labelled KITTI clips they show the networks what the clips lack: turns of
4-7 degrees a frame, a lead vehicle filling a third of the image, and highway speeds (2-3 m a frame), with labels
on the moving vehicle too (the classical teacher's flow there follows its own matching, not the truth). These
labels are synthetic ground truth, not pseudo-labels; the model card says which models saw them.

Street ``n`` of :func:`synthetic_sources` is the kind ``KINDS[n % 3]`` at ``SPEEDS[(n // 3) % 3]`` times its speed,
drawn from seed ``SEED_BASE + n``: seeds far from the wide protocol's (seed 0), so its synthetic conditions stay
unseen. Only forward pairs one frame apart carry labels (the renderer's flow points to the next frame).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..data.synthetic import (Scene, SyntheticFrame, make_following_scene, make_scene, make_turning_scene,
                              render_sequence)
from .sources import StereoSource, read_through_source

KINDS = ("street", "turn", "follow")
SPEEDS = (1.0, 2.0, 3.0)  # times the scene's own ~1 m a frame: residential to highway
SEED_BASE = 1000
FRAMES = 16


def street_scene(n: int) -> Scene:
    """Street ``n``'s scene (see the module doc)."""
    kind, factor, seed = KINDS[n % len(KINDS)], SPEEDS[(n // len(KINDS)) % len(SPEEDS)], SEED_BASE + n
    if kind == "turn":
        scene = make_turning_scene(seed)
        return make_turning_scene(seed, speed=scene.speed * factor)
    scene = make_following_scene(seed) if kind == "follow" else make_scene(seed)
    return replace(scene, speed=scene.speed * factor, van_speed=scene.van_speed * factor)


class SyntheticStreet:
    """One rendered street: its images (``image(position, right)``, as a frame sequence reads them) and the
    exact labels of its forward one-frame pairs (``labels(i0, i1)``)."""

    def __init__(self, frames: list[SyntheticFrame]) -> None:
        self.frames = frames

    def image(self, position: int, right: bool) -> np.ndarray:
        frame = self.frames[position]
        return frame.right if right else frame.left

    def labels(self, i0: int, i1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(flow, flow_valid, disparity, disparity_valid)`` of the pair ``i0 -> i1 = i0 + 1``: the exact flow
        of frame ``i0`` towards the next frame and its exact disparity. Other pairs have no labels."""
        if i1 != i0 + 1:
            raise ValueError(f"a synthetic street labels forward pairs one frame apart only, not {i0} -> {i1}")
        frame = self.frames[i0]
        return frame.flow, frame.flow_valid, frame.disparity, frame.disparity_valid


def synthetic_sources(count: int, size: tuple[int, int], frames: int = FRAMES) -> list[StereoSource]:
    """``count`` synthetic streets rendered at the training ``size`` (about 0.1-0.3 s a frame at 448x128), each a
    stereo source of ``frames`` frames whose pairs are the forward one-frame pairs, labelled exactly."""
    if count < 0:
        raise ValueError(f"the number of synthetic streets must be >= 0, got {count}")
    sources = []
    for n in range(count):
        rendered = render_sequence(frames, size[0], size[1], seed=SEED_BASE + n, scene=street_scene(n))
        street = SyntheticStreet(rendered)
        name = f"synthetic-{n}"
        sources.append(read_through_source(name, "synthetic", street, frames, rendered[0].camera,
                                           exact_labels=street, max_gap=1, both_directions=False))
    return sources
