"""The sub-pixel refinement of SGBM's disparity (``egomotion.frontends.classical.stereo.refine_subpixel``): a
1-D Lucas-Kanade step along the rows that removes the pull of SGBM's interpolation towards whole pixels."""
from __future__ import annotations

import cv2
import numpy as np

from egomotion.data.synthetic import render_sequence
from egomotion.frontends.classical import ClassicalFrontend
from egomotion.frontends.classical.stereo import refine_subpixel
from egomotion.images import to_gray


def _shifted_pair(shift: float, width: int = 448, height: int = 128):
    """A textured left image and a right one that is it shifted by ``shift`` px (``left(x) = right(x - shift)``),
    15 grey levels brighter (refinement removes the window's means)."""
    base = cv2.GaussianBlur(np.random.default_rng(0).random((height, width + 120)).astype(np.float32) * 255,
                            (0, 0), 2.0)
    cols, rows = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    left = cv2.remap(base, cols + 60, rows, cv2.INTER_CUBIC)
    right = cv2.remap(base, cols + 60 + shift, rows, cv2.INTER_CUBIC) + 15
    return np.clip(left, 0, 255).astype(np.uint8), np.clip(right, 0, 255).astype(np.uint8)


def test_a_whole_pixel_disparity_moves_to_the_true_fraction():
    left, right = _shifted_pair(7.3)
    start = np.full(left.shape, 7.0, np.float32)
    refined, valid = refine_subpixel(left, right, start, np.ones(left.shape, bool), window=15, iterations=1)
    inner = refined[10:-10, 20:-20]
    assert valid[10:-10, 20:-20].all()
    # one Gauss-Newton step from 0.3 px off: measured 7.36 (uint8 images, a linearised step, linear sampling)
    assert abs(float(np.median(inner)) - 7.3) < 0.1


def test_a_step_is_bounded_and_flat_or_invalid_pixels_keep_their_disparity():
    left, right = _shifted_pair(9.0)
    start = np.full(left.shape, 7.0, np.float32)  # 2 px off: beyond what a refinement may move
    valid = np.ones(left.shape, bool)
    valid[:, :100] = False
    refined, kept = refine_subpixel(left, right, start, valid, window=15, iterations=1)
    assert np.all(np.abs(refined[kept] - 7.0) <= 0.5 + 1e-6)
    assert not kept[:, :100].any() and np.all(refined[:, :100] == 0)
    flat = np.full_like(left, 128)
    same, _ = refine_subpixel(flat, flat, start, np.ones(left.shape, bool), window=15, iterations=1)
    np.testing.assert_array_equal(same, start)


def test_the_refined_disparity_of_the_synthetic_street_is_less_locked_to_whole_pixels():
    """SGBM's sub-pixel disparities crowd at whole pixels (on the synthetic street at 448x128, 47 % of them within
    a quarter pixel above one); the refined ones are spread more evenly over the fractions."""
    frame = render_sequence(1, 448, 128, seed=0)[0]
    grey_left, grey_right = to_gray(frame.left), to_gray(frame.right)
    shares = []
    for iterations in (0, 1):
        frontend = ClassicalFrontend(disparity_refine_iterations=iterations)
        disparity, valid = frontend.disparity(grey_left, grey_right, (448, 128))
        fractions = np.modf(disparity[valid])[0]
        shares.append(float(np.mean(fractions < 0.25)))
    assert shares[0] > 0.4 and shares[1] < shares[0] - 0.05, shares
