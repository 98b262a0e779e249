"""The estimator reuses the previous step's prepared left_t1 as left_t only when the pixels are the same."""
from __future__ import annotations

import numpy as np

from egomotion.data.kitti import open_kitti_sequence
from egomotion.estimator import Estimator, EstimatorConfig
from egomotion.frontends.classical import ClassicalFrontend


def _estimator() -> Estimator:
    return Estimator(ClassicalFrontend(), EstimatorConfig(size=(448, 128)))


def test_reused_left_image_gives_the_same_motion_as_a_fresh_estimator(sample_root):
    seq = open_kitti_sequence(sample_root, "06")
    f0, f1, f2 = seq.frame(0), seq.frame(1), seq.frame(2)
    chained = _estimator()
    chained.step(f0.left, f0.right, f1.left, seq.camera)
    assert chained._last_left_t1 is not None  # the cache was filled
    second = chained.step(f1.left, f1.right, f2.left, seq.camera)
    fresh = _estimator().step(f1.left, f1.right, f2.left, seq.camera)
    np.testing.assert_array_equal(second.pose, fresh.pose)


def test_a_buffer_overwritten_in_place_is_not_mistaken_for_the_cached_image(sample_root):
    seq = open_kitti_sequence(sample_root, "06")
    f0, f1, f3 = seq.frame(0), seq.frame(1), seq.frame(3)
    buffer = f1.left.copy()
    chained = _estimator()
    chained.step(f0.left, f0.right, buffer, seq.camera)
    buffer[...] = f3.left  # a caller that reuses its image buffer for the next frame
    second = chained.step(buffer, f3.right, f1.left, seq.camera)
    fresh = _estimator().step(f3.left, f3.right, f1.left, seq.camera)
    np.testing.assert_array_equal(second.pose, fresh.pose)


def test_a_frame_prepared_ahead_gives_the_same_motion_without_its_disparity_work(sample_root):
    """Estimator.prepare (what the worker runs between frames) does the SGBM half ahead: the step that uses
    it reports no disparity time of its own and gives exactly the motion of a plain step."""
    seq = open_kitti_sequence(sample_root, "06")
    f0, f1, f2 = seq.frame(0), seq.frame(1), seq.frame(2)
    estimator = _estimator()
    prepared = estimator.prepare(f1.left, f1.right, seq.camera)
    ahead = estimator.step(f1.left, f1.right, f2.left, seq.camera, prepared=prepared)
    plain = _estimator().step(f1.left, f1.right, f2.left, seq.camera)
    np.testing.assert_array_equal(ahead.pose, plain.pose)
    np.testing.assert_array_equal(ahead.inlier_mask, plain.inlier_mask)
    assert "disparity" not in ahead.timings_ms and ahead.timings_ms["prepared_ahead"] > 0
    assert "disparity" in plain.timings_ms

    # a prepared frame of other arrays (here: equal pixels, another buffer) is ignored, not trusted
    other = estimator.step(f1.left.copy(), f1.right, f2.left, seq.camera, prepared=prepared)
    assert "disparity" in other.timings_ms and "prepared_ahead" not in other.timings_ms
    np.testing.assert_array_equal(other.pose, plain.pose)
