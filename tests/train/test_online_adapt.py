"""Online adaptation's pieces (egomotion.train.online): the ring of a stream's recent frames, its held-back split
and the swap decision."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.camera import Camera
from egomotion.train.dataset import build_pairs
from egomotion.train.online import FrameRing, memory_source, should_swap, split_held_back

CAMERA = Camera(fx=700.0, fy=700.0, cx=600.0, cy=180.0, baseline=0.54, width=1200, height=360)


def frame(value: int, camera: Camera = CAMERA) -> tuple[np.ndarray, np.ndarray]:
    left = np.full((camera.height, camera.width), value, np.uint8)
    return left, left + 1


def filled(count: int, capacity: int = 8) -> FrameRing:
    ring = FrameRing(capacity, (448, 128))
    for seq in range(count):
        ring.add(seq, *frame(seq), CAMERA)
    return ring


def test_the_ring_keeps_the_last_frames_at_the_model_size_with_their_camera_scaled():
    ring = filled(11)
    snapshot = ring.snapshot()
    assert ring.full and [f.seq for f in snapshot.frames] == list(range(3, 11))  # bounded: the oldest went
    assert all(f.left.shape == f.right.shape == (128, 448) for f in snapshot.frames)
    assert snapshot.frames[0].left[0, 0] == 3 and snapshot.frames[0].right[0, 0] == 4
    assert snapshot.camera == CAMERA.scaled(448, 128)


def test_a_ring_for_a_grey_model_keeps_grey_images():
    ring = FrameRing(2, (448, 128), grey=True)
    colour = np.zeros((CAMERA.height, CAMERA.width, 3), np.uint8)
    colour[..., 1] = 200
    ring.add(0, colour, colour, CAMERA)
    frame = ring.snapshot().frames[0]
    assert frame.left.shape == (128, 448) and frame.left[0, 0] == frame.right[0, 0] == round(0.587 * 200)


def test_the_ring_counts_the_frames_since_its_last_snapshot_and_restarts_on_a_new_calibration():
    ring = filled(8)
    assert ring.fresh == 8
    ring.snapshot()
    ring.add(8, *frame(8), CAMERA)
    assert ring.fresh == 1 and len(ring) == 8
    other = Camera(fx=710.0, fy=710.0, cx=600.0, cy=180.0, baseline=0.54, width=1200, height=360)
    ring.add(9, *frame(9, other), other)  # no pair spans two calibrations
    assert len(ring) == 1 and ring.fresh == 1 and ring.snapshot().camera == other.scaled(448, 128)


def test_the_held_back_pairs_are_the_most_recent_and_share_no_frame_with_the_trained_ones():
    frames = filled(8).snapshot().frames
    train, held = split_held_back(frames, 3)
    assert [f.seq for f in train] == [0, 1, 2, 3] and [f.seq for f in held] == [4, 5, 6, 7]
    # each part's pairs are its consecutive frames (both time orders), so no held-back pair was trained on
    assert len(build_pairs([memory_source(train, CAMERA)])) == 6
    assert len(build_pairs([memory_source(held, CAMERA)])) == 6
    with pytest.raises(ValueError, match="at least 6 frames"):
        split_held_back(frames[:5], 3)  # 4 held back, 1 left: no pair to train on
    with pytest.raises(ValueError, match="at least one pair"):
        split_held_back(frames, 0)


def test_a_swap_needs_the_held_back_loss_to_fall_by_the_margin():
    assert should_swap(0.100, 0.097, 0.02)  # 3 % lower
    assert not should_swap(0.100, 0.099, 0.02)  # 1 %: noise
    assert should_swap(0.100, 0.098, 0.02)  # exactly the margin
    assert not should_swap(0.100, 0.101, 0.0)  # worse
    assert should_swap(0.100, 0.100, 0.0)  # margin 0: equal is enough
    assert not should_swap(0.100, float("nan"), 0.0) and not should_swap(float("inf"), 0.05, 0.0)
