"""The learned front end guided by a motion prior: the flow network measures the residual on the pre-warped t+1
image, and a chain's restart is guided by a sparse estimate on the network's disparity (the shipped model, the
bundled KITTI 06 sample)."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.data.kitti import open_kitti_sequence
from egomotion.estimator_options import EstimatorOptions
from egomotion.frontends import make_frontend
from egomotion.guide import PairGuide
from egomotion.images import resize
from egomotion.odometry import SequenceOdometry

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SIZE = (448, 128)


@pytest.fixture(scope="module")
def sample(sample_root):
    sequence = open_kitti_sequence(sample_root, "06")
    return sequence, sequence.camera.scaled(*SIZE)


def _images(sequence, index):
    frame = sequence.frame(index)
    return resize(frame.left, *SIZE), resize(frame.right, *SIZE)


def _relative(sequence, a, b):
    return np.linalg.inv(sequence.gt_poses[a]) @ sequence.gt_poses[b]


def test_an_identity_prior_gives_the_unguided_flow_and_a_bad_prior_is_named(sample):
    sequence, camera = sample
    frontend = make_frontend("learned")
    (left, right), (following, _) = _images(sequence, 0), _images(sequence, 1)
    unguided = frontend.predict(left, right, following, camera)
    guided = frontend.predict(left, right, following, camera, motion_prior=np.eye(4))
    np.testing.assert_allclose(guided.flow, unguided.flow, atol=1e-4)  # no warp, nothing to compose
    assert "flow_prior" in guided.timings_ms and "flow_prior" not in unguided.timings_ms
    with pytest.raises(ValueError, match="motion_prior must be a finite 4x4 pose"):
        frontend.predict(left, right, following, camera, motion_prior=np.full((4, 4), np.nan))
    off = make_frontend("learned", motion_prior=False)
    assert not off.uses_motion_prior
    np.testing.assert_array_equal(off.predict(left, right, following, camera, motion_prior=_relative(sequence, 0, 1)).flow,
                                  off.predict(left, right, following, camera).flow)


def test_the_guided_flow_measures_what_the_guess_got_wrong(sample):
    # pairs three frames apart (~2.5 m, a highway's pair): guided by the motion of the pair before (a constant-
    # velocity guess) the estimates are closer to the truth than the unguided network's, and a guess 30 % too long
    # or too short is corrected: the network measures the residual instead of echoing the guess
    sequence, _ = sample
    guided_estimator = EstimatorOptions(frontend="learned", size="448x128").build()
    unguided_estimator = EstimatorOptions(frontend="learned", size="448x128", motion_prior=False).build()
    errors: dict[str, list[float]] = {"unguided": [], "previous": [], "long": [], "short": []}
    for start in (3, 12, 21, 30, 39):
        frame, following = sequence.frame(start), sequence.frame(start + 3).left
        truth = _relative(sequence, start, start + 3)
        guesses = {"previous": _relative(sequence, start - 3, start)}
        for name, factor in (("long", 1.3), ("short", 0.7)):
            guesses[name] = truth.copy()
            guesses[name][:3, 3] *= factor
        motions = {"unguided": unguided_estimator.step(frame.left, frame.right, following, sequence.camera)}
        for name, guess in guesses.items():
            motions[name] = guided_estimator.step(frame.left, frame.right, following, sequence.camera,
                                                  guide=PairGuide(prior=guess))
        for name, motion in motions.items():
            errors[name].append(np.linalg.norm(motion.pose[:3, 3] - truth[:3, 3]) / np.linalg.norm(truth[:3, 3]))
    means = {name: float(np.mean(values)) for name, values in errors.items()}
    assert means["previous"] < 0.8 * means["unguided"], means
    assert max(errors["long"]) < 0.1 and max(errors["short"]) < 0.1, errors


def test_a_restart_is_guided_by_a_sparse_estimate_on_the_networks_disparity(sample):
    sequence, camera = sample
    estimator = EstimatorOptions(frontend="learned", size="448x128").build()
    assert estimator.uses_motion_prior and estimator.sparse_guides
    frame0, frame3 = sequence.frame(0), sequence.frame(3)
    prepared = estimator.prepare(frame0.left, frame0.right, sequence.camera)
    following = resize(frame3.left, *SIZE)
    pose = estimator.frontend.sparse_motion(prepared.frontend_state, following, camera)
    truth = _relative(sequence, 0, 3)
    assert pose is not None
    assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.15 * np.linalg.norm(truth[:3, 3])
    # and the sequence layer uses it: the chain's first pair is measured guided
    odometry = SequenceOdometry(estimator)
    odometry.begin(0, frame0.left, frame0.right, sequence.camera)
    measurement = odometry.measure(3, frame3.left, sequence.camera)
    assert measurement.guide is not None and "sparse_guide" in measurement.timings_ms
