"""The symmetric disparity (``ExactRefinementConfig.symmetric_disparity``) in the estimator and the sequence layer:
a pair's geometry fits its t+1 frame's prepared disparity only where that frame is this pair's, every way of
running a sequence gives the motions of doing it pair by pair, and each frame's disparity is still made once."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from egomotion.data.kitti import open_kitti_sequence
from egomotion.estimator import Estimator
from egomotion.estimator_options import EstimatorOptions
from egomotion.odometry import SequenceOdometry, estimate_sequence

from motion_support import assert_same_motions


def _estimator(symmetric: bool = True, **options) -> Estimator:
    built = EstimatorOptions(**options).build()
    config = built.config
    return Estimator(built.frontend, replace(config, exact=replace(config.exact, symmetric_disparity=symmetric)))


def _pair_by_pair(sequence, estimator: Estimator) -> list:
    """Each pair stepped on its own with its guide and its t+1 frame prepared: the reference."""
    odometry = SequenceOdometry(estimator)
    frames = [sequence.frame(i) for i in range(len(sequence))]
    motions = []
    for a, b in zip(frames, frames[1:]):
        following = estimator.prepare(b.left, b.right, sequence.camera)
        motion = estimator.step(a.left, a.right, b.left, sequence.camera, guide=odometry.guide(a.index, b.index),
                                following=following)
        odometry.record(a.index, b.index, motion)
        motions.append(motion)
    return motions


@pytest.fixture(scope="module")
def sequence(sample_root):
    return open_kitti_sequence(sample_root, "06").truncated(6)


def test_solve_fits_only_this_pairs_own_t1_frame(sequence):
    f0, f1 = sequence.frame(0), sequence.frame(1)
    camera = sequence.camera
    symmetric, plain = _estimator(), _estimator(symmetric=False)
    assert symmetric.uses_following_disparity and not plain.uses_following_disparity
    assert not _estimator(linear_only=True).uses_following_disparity
    following = symmetric.prepare(f1.left, f1.right, camera)
    alone = plain.step(f0.left, f0.right, f1.left, camera)
    # the setting off, or a prepared frame of other arrays (equal pixels): exactly the pair alone
    assert_same_motions([plain.step(f0.left, f0.right, f1.left, camera, following=following)], [alone])
    assert_same_motions([symmetric.step(f0.left, f0.right, f1.left.copy(), camera, following=following)], [alone])
    assert_same_motions([symmetric.step(f0.left, f0.right, f1.left, camera)], [alone])
    used = symmetric.step(f0.left, f0.right, f1.left, camera, following=following)
    assert used.ok and not np.array_equal(used.pose, alone.pose)
    assert np.linalg.norm(used.pose[:3, 3] - alone.pose[:3, 3]) < 0.05  # a refinement, not another motion


@pytest.mark.parametrize("overlap", [True, False])
def test_a_sequence_run_gives_the_pair_by_pair_motions_and_makes_each_disparity_once(sequence, overlap):
    estimator = _estimator()
    calls = []
    disparity = estimator.frontend.disparity

    def counted(*args, **kwargs):
        calls.append(1)
        return disparity(*args, **kwargs)

    estimator.frontend.disparity = counted
    motions = estimate_sequence(sequence, estimator, overlap=overlap)
    assert len(calls) == len(sequence)  # each frame's SGBM once, for the pair it ends and the pair it starts
    del estimator.frontend.disparity
    assert_same_motions(motions, _pair_by_pair(sequence, estimator))


def test_split_processes_give_one_processs_motions(sample_root):
    sequence = open_kitti_sequence(sample_root, "06").truncated(12)
    estimator = _estimator()
    assert_same_motions(estimate_sequence(sequence, estimator, processes=2), estimate_sequence(sequence, estimator))


def test_a_stream_prepares_the_arriving_frame_once_for_both_its_pairs(sequence):
    """The worker's way (SequenceOdometry): the arriving frame prepared for its pair's geometry is held as the next
    pair's prepared frame, so ``prepare_previous`` has nothing left to do; without the setting nothing is prepared."""
    camera = sequence.camera
    f0, f1 = sequence.frame(0), sequence.frame(1)
    assert SequenceOdometry(_estimator(symmetric=False)).prepare_following(f1.left, f1.right, camera) is None
    estimator = _estimator()
    odometry = SequenceOdometry(estimator)
    odometry.begin(0, f0.left, f0.right, camera)
    measurement = odometry.measure(1, f1.left, camera)
    following = odometry.prepare_following(f1.left, f1.right, camera)
    motion = estimator.solve(measurement, following)
    odometry.advance(1, f1.left, f1.right, camera, motion, following)
    odometry.prepare_previous()
    assert odometry.previous.prepared is following
    assert_same_motions([motion], _pair_by_pair(sequence.window(0, 2), estimator))
