"""The sparse stereo step (GFTT + KLT + PnP on a disparity): the OpenCV peer's estimate and the guide of pairs
without a previous motion. Bounds from measurements on the synthetic street (noted inline)."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.data.synthetic import render_sequence
from egomotion.geometry import so3_log
from egomotion.geometry.sparse_pnp import SparsePnPConfig, sparse_pnp_motion
from egomotion.images import to_gray


@pytest.fixture(scope="module")
def street():
    return render_sequence(2, 448, 128, seed=0)


def test_the_sparse_step_recovers_the_street_s_motion(street):
    a, b = street
    valid = a.disparity_valid
    depth = a.camera.depth_from_disparity(np.where(valid, a.disparity, 0.0).astype(np.float32))
    result = sparse_pnp_motion(to_gray(a.left), to_gray(b.left), depth, valid, a.camera)
    assert result.pose is not None, result.reason
    # measured: 2.1 cm of a 0.9 m step and 2.1 mrad, from 55 PnP inliers of 107 matches (a guess, not the estimate)
    assert np.linalg.norm(result.pose[:3, 3] - a.pose[:3, 3]) < 0.05
    rotation_error = np.linalg.norm(so3_log(result.pose[:3, :3].T @ a.pose[:3, :3]))
    assert float(rotation_error) < 5e-3
    assert len(result.inlier_rows) >= SparsePnPConfig().min_inliers and result.matches >= len(result.inlier_rows)
    assert valid[result.inlier_rows, result.inlier_cols].all()  # inliers have a depth
    assert {"corners", "klt", "pnp"} <= set(result.timings_ms)


def test_a_textureless_pair_gives_no_estimate_and_says_why(street):
    camera = street[0].camera
    flat = np.full((camera.height, camera.width), 128, np.uint8)
    depth = np.full(flat.shape, 10.0, np.float32)
    result = sparse_pnp_motion(flat, flat, depth, np.ones(flat.shape, bool), camera)
    assert result.pose is None and "corners" in result.reason
