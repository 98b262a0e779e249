"""Sharp turns: the turning synthetic street; at 448x128 a guided DIS that keeps the reach of its pyramid when the
motion prior is stale (a turn's change of yaw rate); at native a sparse guide that finds the turn's yaw where KLT
loses every corner. Bounds come from measurements noted inline."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from egomotion.data.synthetic import make_turning_scene, render_sequence
from egomotion.estimator import Estimator, EstimatorConfig
from egomotion.guide import PairGuide
from egomotion.frontends.classical import ClassicalFrontend, dis_coarsest_scale
from egomotion.geometry import so3_exp
from egomotion.geometry.rotation_search import rotation_homography, search_yaw


SCENE = dict(seed=1, frames_before_turn=-4.0)  # the rig is 4 frames into the turn at frame 0


@pytest.fixture(scope="module")
def turning():
    """Seven frames at 448x128 inside the turn of a turning street."""
    return render_sequence(7, 448, 128, seed=SCENE["seed"], scene=make_turning_scene(**SCENE))


def _yaw_deg(pose: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(pose[0, 2], pose[2, 2])))


def _angle_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))))


def test_the_turning_street_turns_and_its_ground_truth_holds(turning):
    scene = make_turning_scene(**SCENE)
    rate = np.degrees(scene.speed / scene.turn.radius)
    assert 4.0 < rate < 7.5  # 9-13 m of radius at 0.85-1.15 m a frame
    for f, g in zip(turning, turning[1:]):
        assert abs(_yaw_deg(f.pose) - rate) < 0.6  # the rig's small yaw oscillation rides on the turn
        np.testing.assert_allclose(f.pose_world @ f.pose, g.pose_world, atol=1e-12)
        # the next image sampled at x + flow is this image on the static pixels the flow reaches
        h, w = f.left.shape
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        warped = cv2.remap(g.left.astype(np.float32), u + f.flow[..., 0], v + f.flow[..., 1], cv2.INTER_LINEAR)
        static = f.flow_valid & ~f.moving_mask
        assert static.mean() > 0.4
        assert np.median(np.abs(warped - f.left)[static]) < 2.0
    # the whole path: 90 degrees of heading from the main street into the cross street
    assert abs(np.degrees(scene.turn.angle) - 90.0) < 1e-9
    end = scene.camera_pose(60.0)
    assert abs(_yaw_deg(end) - 90.0) < 4.0 and end[0, 3] > scene.turn.radius


def test_the_second_guided_pass_keeps_dis_coarsest_pyramid_level():
    """At 448x128 the 128 rows are exactly the 16 patches of 8 px that DIS's coarsest level (4) needs: the guided
    crop (rows 10-118) drops it to 3; the crop of the second pass (``guided_retry_valid``) keeps every row and
    crops only columns. Larger sizes keep the level with the crop on every side, so they need no second pass."""
    frontend = ClassicalFrontend()
    patch = 8  # the ULTRAFAST preset's
    assert frontend.flow_region(128, 448, guided=True) == (slice(10, 118), slice(10, 438))
    assert frontend.flow_region(128, 448, guided=True, keep_pyramid=True) == (slice(0, 128), slice(10, 438))
    assert dis_coarsest_scale(448, 128, patch) == 4 and dis_coarsest_scale(428, 108, patch) == 3
    for width, height in ((448, 128), (512, 160), (640, 192), (320, 96)):
        rows, cols = frontend.flow_region(height, width, guided=True, keep_pyramid=True)
        assert (dis_coarsest_scale(cols.stop - cols.start, rows.stop - rows.start, patch)
                == dis_coarsest_scale(width, height, patch))
        assert cols.start > 0
    assert frontend.flow_region(160, 512, guided=True, keep_pyramid=True) == frontend.flow_region(160, 512, guided=True)
    with pytest.raises(ValueError, match="guided_retry_valid"):
        ClassicalFrontend(guided_retry_valid=1.5)


def test_a_stale_prior_in_a_sharp_turn_still_finds_the_rotation(turning):
    """Each pair guided by its true motion with 10 degrees less yaw (a prior from before the turn): DIS must
    recover a ~45 px residual at 448x128, beyond the cropped pyramid's reach. Measured on these six pairs: without
    the second pass two pairs stayed near the prior (rotation errors 4.1 and 4.8 degrees), with it the largest
    error is 0.04 degrees (on 15 pairs of seed 0's turn: 5 above 0.3 degrees, up to 9.3, against at most 0.08).
    The guided flow that failed passed the checks on 0-4 % of the pixels; with the prior right, on 36-44 %."""
    errors = {}
    for retry in (None, 0.15):
        estimator = Estimator(ClassicalFrontend(guided_retry_valid=retry), EstimatorConfig(size=None))
        errors[retry] = []
        for f, g in zip(turning, turning[1:]):
            stale = f.pose.copy()
            stale[:3, :3] = so3_exp(np.array([0.0, -np.radians(10.0), 0.0])) @ f.pose[:3, :3]
            motion = estimator.step(f.left, f.right, g.left, f.camera, guide=PairGuide(prior=stale))
            errors[retry].append(_angle_deg(f.pose[:3, :3].T @ motion.pose[:3, :3]))
    assert max(errors[0.15]) < 0.5, errors
    assert max(errors[None]) > 2.0, errors  # the failure the second pass is for (the default before it)


def test_a_good_prior_needs_no_second_pass(turning):
    """With the true motion as the prior the guided flow passes the checks on far more than
    ``guided_retry_valid`` of the region, so the flow is exactly the single pass's."""
    once, twice = ClassicalFrontend(guided_retry_valid=None), ClassicalFrontend()
    f, g = turning[0], turning[1]
    a = once.predict(f.left, f.right, g.left, f.camera, motion_prior=f.pose)
    b = twice.predict(f.left, f.right, g.left, f.camera, motion_prior=f.pose)
    np.testing.assert_array_equal(a.flow, b.flow)
    rows, cols = twice.flow_region(*f.left.shape, guided=True)
    assert a.flow_valid[rows, cols].mean() > 2 * twice.config.guided_retry_valid


# -- native: a pair without a prior deep in the turn, beyond KLT's reach ---------------------------------------------

@pytest.fixture(scope="module")
def sharp_pair():
    """Two frames 11.3 degrees apart inside the turn (seed 0's turn at twice its speed: pairs two frames apart),
    rendered at 620x188, the size native KITTI's DIS and SGBM work at."""
    base = make_turning_scene(0)
    scene = make_turning_scene(0, frames_before_turn=-4.0, speed=2 * base.speed)
    return render_sequence(2, 620, 188, seed=0, scene=scene)


def test_the_yaw_search_finds_a_pure_rotation(sharp_pair):
    """``left`` turned by an exact yaw (its rotation homography): the search recovers it to a fraction of its
    1-degree grid, in either direction."""
    f = sharp_pair[0]
    for degrees in (-12.0, 7.5):
        rotation = so3_exp(np.array([0.0, np.radians(degrees), 0.0]))
        homography = rotation_homography(f.camera, rotation)
        following = cv2.warpPerspective(f.left, homography, f.camera.size, flags=cv2.INTER_LINEAR)  # left at H^-1 x
        found = search_yaw(f.left, following, f.camera)
        assert abs(_yaw_deg(found) - degrees) < 0.3, (_yaw_deg(found), degrees)


def test_a_sharp_turn_without_a_prior_gets_a_sparse_guide(sharp_pair):
    """KLT's pyramid loses every corner of this pair (the rotation moves them ~70 px at 620 px wide): the sparse
    guide found nothing and the pair ran unguided (at native on the synthetic turn two frames apart, unguided DIS
    then passed the checks on 0.3 % of the pixels and the pose was 8.4 degrees off). With the yaw search KLT tracks
    again from the rotation's guess, the guide is within half a degree, and the guided pair keeps more valid flow."""
    f, g = sharp_pair
    truth = f.pose[:3, :3]
    assert _angle_deg(truth) > 10.0
    results = {}
    for search in (False, True):
        # the corners' guide alone: the photometric search, the last resort after them, is tested on its own
        frontend = ClassicalFrontend(sparse_yaw_search=search, sparse_photometric_search=False)
        estimator = Estimator(frontend, EstimatorConfig(size=None))
        prepared = estimator.prepare(f.left, f.right, f.camera)
        guide = estimator.frontend.sparse_motion(prepared.frontend_state, g.left, f.camera)
        motion = estimator.step(f.left, f.right, g.left, f.camera)  # no prior: the chain's first pair
        results[search] = (guide, motion)
    assert results[False][0] is None  # the failure the search is for (the default before it)
    guide, motion = results[True]
    assert guide is not None and _angle_deg(truth.T @ guide[:3, :3]) < 0.5
    assert _angle_deg(truth.T @ motion.pose[:3, :3]) < 0.1
    assert motion.valid_mask.mean() > results[False][1].valid_mask.mean()


def test_an_unguided_pair_that_keeps_almost_no_flow_is_measured_again_from_the_turns_yaw():
    """Without priors (the paper's pipeline, ``motion_prior=False``) a pair 17.6 degrees apart: unguided DIS did
    not converge (flow valid on 0.2 % of the image, the pose 18 degrees off); measured again guided by the yaw
    search's rotation (``unguided_retry_valid``) it keeps ~11 % and is within 0.11 degrees. Unguided pairs that
    converge keep far more than the 5 % that triggers the retry (docs/benchmarks.md, "Turns at native")."""
    base = make_turning_scene(0)
    f, g = render_sequence(2, 448, 128, seed=0, scene=make_turning_scene(0, frames_before_turn=-3.0,
                                                                          speed=3 * base.speed))
    truth = f.pose[:3, :3]
    assert _angle_deg(truth) > 15.0
    errors, kept = {}, {}
    for retry in (None, 0.05):
        estimator = Estimator(ClassicalFrontend(unguided_retry_valid=retry),
                              EstimatorConfig(size=None, motion_prior=False))
        motion = estimator.step(f.left, f.right, g.left, f.camera)
        errors[retry], kept[retry] = _angle_deg(truth.T @ motion.pose[:3, :3]), motion.valid_mask.mean()
        assert ("unguided_retry" in motion.timings_ms) == (retry is not None)
    assert errors[None] > 5.0 and kept[None] < 0.01, (errors, kept)  # the failure the retry is for
    assert errors[0.05] < 0.3 and kept[0.05] > 0.05, (errors, kept)
    with pytest.raises(ValueError, match="unguided_retry_valid"):
        ClassicalFrontend(unguided_retry_valid=-0.1)
