"""The motion prior: the flow a rigid motion predicts from disparity (``egomotion.geometry.rigid_flow``), the
classical front end's DIS on the next image pre-warped by it, and the sequence layer's rules for when a
sequence's previous motion guides the next pair (``egomotion.guide``, ``egomotion.odometry.SequenceOdometry``). Bounds come from measurements on the synthetic street (noted inline)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from egomotion.data.synthetic import make_following_scene, render_sequence
from egomotion.estimator import Estimator, EstimatorConfig
from egomotion.estimator_options import EstimatorOptions
from egomotion.guide import MAX_PRIOR_TRANSLATION_M, MIN_PRIOR_JUDGED_FRACTION, PairGuide, guiding_pose, may_guide
from egomotion.odometry import SequenceOdometry
from egomotion.frontends.classical import ClassicalFrontend
from egomotion.geometry import rigid_flow, so3_exp
from egomotion.motion import Motion



@pytest.fixture(scope="module")
def street():
    """Nine frames of the synthetic street at 448x128 (exact disparity, flow and poses)."""
    return render_sequence(9, 448, 128, seed=0)


def _gt_disparity(frame) -> np.ndarray:
    return np.where(frame.disparity_valid, frame.disparity, 0.0).astype(np.float32)


def test_rigid_flow_is_the_flow_of_the_static_scene(street):
    frame = street[0]
    flow = rigid_flow(_gt_disparity(frame), frame.camera, frame.pose)
    static = frame.flow_valid & frame.disparity_valid & ~frame.moving_mask
    assert np.abs(flow - frame.flow)[static].max() < 1e-3  # measured 6.5e-5 px (float32)


def test_rigid_flow_at_zero_disparity_is_the_rotation_alone(street):
    camera = street[0].camera
    pose = np.eye(4)
    pose[:3, :3] = so3_exp(np.array([0.01, -0.02, 0.005]))
    pose[:3, 3] = [0.3, -0.1, 1.5]  # translation moves no point at infinity
    far = rigid_flow(np.zeros((camera.height, camera.width), np.float32), camera, pose)
    rotation_only = pose.copy()
    rotation_only[:3, 3] = 0.0
    near = rigid_flow(np.full((camera.height, camera.width), 5.0, np.float32), camera, rotation_only)
    np.testing.assert_allclose(far, near, atol=1e-3)
    assert np.abs(far).max() > 5.0


def test_rigid_flow_sends_points_behind_the_next_camera_out_of_the_image(street):
    camera = street[0].camera
    pose = np.eye(4)
    pose[2, 3] = 30.0  # 30 m forward: every point nearer than that ends up behind camera t+1
    near = rigid_flow(np.full((camera.height, camera.width), camera.fx * camera.baseline / 10.0, np.float32),
                      camera, pose)
    assert np.abs(near).min() > max(camera.width, camera.height)


def test_rigid_flow_rejects_a_wrong_size_or_pose(street):
    camera = street[0].camera
    with pytest.raises(ValueError, match="disparity is 10x10"):
        rigid_flow(np.zeros((10, 10), np.float32), camera, np.eye(4))
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="finite 4x4"):
        rigid_flow(np.zeros((camera.height, camera.width), np.float32), camera, bad)


def test_an_identity_prior_gives_the_unguided_flow_exactly(street):
    frontend = ClassicalFrontend(guided_flow_margin=None)  # DIS on the whole image, guided or not
    a, b = street[0], street[1]
    unguided = frontend.predict(a.left, a.right, b.left, a.camera)
    guided = frontend.predict(a.left, a.right, b.left, a.camera, motion_prior=np.eye(4))
    np.testing.assert_array_equal(guided.flow, unguided.flow)
    np.testing.assert_array_equal(guided.flow_valid, unguided.flow_valid)
    assert "flow_prior" in guided.timings_ms and "flow_prior" not in unguided.timings_ms


def test_guided_flow_is_measured_on_the_kept_region_only(street):
    """Guided, DIS sees what the border keeps plus ``guided_flow_margin``: outside that the flow is 0 and invalid;
    inside the border it is as good as the whole image's (measured on the synthetic street, static pixels: valid
    69.4 against 70.1 %, median error 0.291 against 0.296 px, 90th percentile 0.70 against 0.71 px), and unguided
    pairs are not cropped at all."""
    cropped, whole = ClassicalFrontend(), ClassicalFrontend(guided_flow_margin=None)
    a, b = street[0], street[1]
    height, width = a.left.shape[:2]
    rows, cols = cropped.flow_region(height, width, guided=True)
    assert (rows.start, rows.stop, cols.start, cols.stop) == (10, height - 10, 10, width - 10)  # 22 px border - 12
    assert cropped.flow_region(height, width, guided=False) == (slice(0, height), slice(0, width))
    guided = cropped.predict(a.left, a.right, b.left, a.camera, motion_prior=a.pose)
    outside = np.ones((height, width), bool)
    outside[rows, cols] = False
    assert not guided.flow_valid[outside].any() and not guided.flow[outside].any()
    static = a.flow_valid & ~a.moving_mask & cropped.border_mask(height, width)

    def score(out):
        ok = out.flow_valid & static
        error = np.linalg.norm(out.flow - a.flow, axis=2)[ok]
        return ok.sum() / static.sum(), np.median(error), np.percentile(error, 90)

    share, median, p90 = score(guided)
    whole_share, whole_median, whole_p90 = score(whole.predict(a.left, a.right, b.left, a.camera, motion_prior=a.pose))
    assert share > whole_share - 0.03 and median < 1.1 * whole_median and p90 < 1.1 * whole_p90
    unguided = cropped.predict(a.left, a.right, b.left, a.camera)
    np.testing.assert_array_equal(unguided.flow, whole.predict(a.left, a.right, b.left, a.camera).flow)


def test_a_good_prior_gives_more_and_better_flow_on_a_large_motion(street):
    """Frames two apart (~2 m): the road near the car flows by tens of pixels with a strong gradient, which DIS's
    translation-only patches follow badly; pre-warped by the true motion, DIS measures only small residuals.
    Measured: valid static pixels 15.6 -> 35.2 %, median error 0.59 -> 0.53 px, 90th percentile 1.71 -> 1.31 px."""
    frontend = ClassicalFrontend()
    a, c = street[0], street[2]
    motion = street[0].pose @ street[1].pose
    truth = rigid_flow(_gt_disparity(a), a.camera, motion)
    static = a.disparity_valid & ~a.moving_mask

    def score(out):
        ok = out.flow_valid & static
        error = np.linalg.norm(out.flow - truth, axis=2)[ok]
        return ok.sum() / static.sum(), np.median(error), np.percentile(error, 90)

    unguided = score(frontend.predict(a.left, a.right, c.left, a.camera))
    guided = score(frontend.predict(a.left, a.right, c.left, a.camera, motion_prior=motion))
    assert guided[0] > 1.8 * unguided[0]
    assert guided[1] < unguided[1] and guided[2] < 0.9 * unguided[2]



def test_a_pair_without_a_prior_is_guided_by_its_own_sparse_estimate(street):
    """A chain's first pair (no previous motion) is guided by KLT + PnP on its own frames
    (``sparse_guided_restarts``). Frames two apart (~2 m): measured mean translation error 1.67 cm unguided,
    1.10 cm guided so, over six pairs."""
    errors = {}
    for flag in (False, True):
        estimator = Estimator(ClassicalFrontend(), EstimatorConfig(size=None, sparse_guided_restarts=flag))
        assert estimator.sparse_guides is flag
        found = []
        for i in range(6):
            a, c = street[i], street[i + 2]
            motion = estimator.step(a.left, a.right, c.left, a.camera)
            assert ("sparse_guide" in motion.timings_ms) is flag
            found.append(np.linalg.norm(motion.pose[:3, 3] - (a.pose @ street[i + 1].pose)[:3, 3]))
        errors[flag] = float(np.mean(found))
    assert errors[True] < 0.8 * errors[False], errors
    # a pair that has a prior uses it and makes no sparse estimate of its own
    a, c = street[0], street[2]
    guided = Estimator(ClassicalFrontend(), EstimatorConfig(size=None)).step(
        a.left, a.right, c.left, a.camera, guide=PairGuide(prior=a.pose @ street[1].pose))
    assert "sparse_guide" not in guided.timings_ms and "flow_prior" in guided.timings_ms


def _forward_motion(shape: tuple[int, int] = (128, 448)) -> Motion:
    """An estimated motion 1.1 m straight ahead."""
    pose = np.eye(4)
    pose[2, 3] = 1.1
    return Motion(status="ok", pose=pose, v=pose[:3, 3], w=np.zeros(3), inlier_mask=np.ones(shape, bool),
                  depth=np.ones(shape, np.float32), inlier_ratio=1.0, timings_ms={})


def _guide_after(estimator, motion, start: int, span: int = 1, next_span: int | None = None) -> PairGuide:
    """The guide a sequence gives the pair from ``start`` (spanning ``next_span`` frames, default ``span``) after a
    pair of ``span`` frames that ended at ``start`` with ``motion``."""
    odometry = SequenceOdometry(estimator)
    odometry.record(start - span, start, motion)
    return odometry.guide(start, start + (span if next_span is None else next_span))


def test_a_motion_may_guide_a_pair_by_these_rules():
    shape, moved = (128, 448), _forward_motion()
    pose = moved.pose
    np.testing.assert_array_equal(guiding_pose(moved), pose)
    np.testing.assert_array_equal(guiding_pose(pose), pose)  # a pose will do too
    assert guiding_pose(None) is None
    assert guiding_pose(Motion.no_estimate("no", shape)) is None
    fast = pose.copy()
    fast[2, 3] = MAX_PRIOR_TRANSLATION_M + 1.0
    assert guiding_pose(fast) is None
    spun = np.eye(4)
    spun[:3, :3] = so3_exp(np.array([0.0, 0.8, 0.0]))
    assert guiding_pose(spun) is None
    # a motion judged on almost no pixels (the flow failed nearly everywhere) guides nothing
    blind = replace(moved, judged_fraction=MIN_PRIOR_JUDGED_FRACTION / 10)
    assert guiding_pose(blind) is None and not may_guide(blind)
    np.testing.assert_array_equal(guiding_pose(replace(moved, judged_fraction=0.3)), pose)


def test_the_previous_motion_guides_the_next_pair_inside_a_chain_of_priors():
    estimator = EstimatorOptions().build()
    moved = _forward_motion()
    inside = _guide_after(estimator, moved, 3)
    np.testing.assert_array_equal(inside.prior, moved.pose)
    assert inside.restart_fallback is None
    assert _guide_after(estimator, Motion.no_estimate("no", (128, 448)), 3).empty
    # after a skipped frame the bridging pair spans two frames: no guess for a pair of one, nor the other way
    assert _guide_after(estimator, moved, 3, span=2, next_span=1).empty
    assert _guide_after(estimator, moved, 3, span=1, next_span=2).empty
    np.testing.assert_array_equal(_guide_after(estimator, moved, 6, span=2).prior, moved.pose)  # a drive 2 apart
    odometry = SequenceOdometry(estimator)
    odometry.record(2, 3, moved)
    assert odometry.guide(4, 5).empty  # the pair before did not end where this one starts
    odometry.break_chain()
    assert odometry.guide(3, 4).empty  # a reset, a skipped frame, a failed estimate
    off = EstimatorOptions(motion_prior=False).build()
    assert not off.uses_motion_prior and _guide_after(off, moved, 3).empty
    assert not EstimatorOptions(linear_only=True).build().uses_motion_prior  # the paper's pipeline: pairs alone
    for options in (EstimatorOptions(), EstimatorOptions(linear_only=True), EstimatorOptions(motion_prior=False)):
        assert options.uses_motion_prior == options.build().uses_motion_prior  # known without building
    with pytest.raises(ValueError, match="motion_prior_block"):
        EstimatorConfig(motion_prior_block=0)


def test_the_previous_motion_is_a_restarts_fallback_only_where_the_chain_restarts():
    estimator = EstimatorOptions().build()
    moved = _forward_motion()
    for restart in (8, 16):  # every motion_prior_block frames: no prior, the previous motion as the fallback
        at_restart = _guide_after(estimator, moved, restart)
        assert at_restart.prior is None
        np.testing.assert_array_equal(at_restart.restart_fallback, moved.pose)
    assert _guide_after(estimator, replace(moved, judged_fraction=MIN_PRIOR_JUDGED_FRACTION / 10), 8).empty
    assert _guide_after(estimator, Motion.no_estimate("no", (128, 448)), 8).empty
    assert _guide_after(EstimatorOptions(motion_prior=False).build(), moved, 8).empty


def test_guided_pairs_track_a_fast_synthetic_drive_better(street):
    """Pairs two frames apart (~2 m a pair) through the whole estimator, each guided by the pair before (the
    first has none): measured translation error of the three guided pairs 2.53 / 1.64 / 3.21 cm unguided against
    2.01 / 1.19 / 1.54 cm guided (means 2.46 and 1.58)."""
    errors = {}
    for use_prior in (False, True):
        estimator = Estimator(ClassicalFrontend(), EstimatorConfig(size=None, motion_prior=use_prior))
        previous, gaps = None, []
        for k in range(0, 8, 2):
            a, c = street[k], street[k + 2]
            truth = street[k].pose @ street[k + 1].pose
            prior = guiding_pose(previous) if estimator.uses_motion_prior else None
            motion = estimator.step(a.left, a.right, c.left, a.camera, guide=PairGuide(prior=prior))
            gaps.append(np.linalg.norm(motion.pose[:3, 3] - truth[:3, 3]))
            previous = motion
        errors[use_prior] = float(np.mean(gaps[1:]))
    assert errors[True] < 0.8 * errors[False], errors


def test_guided_by_the_prior_a_truck_ahead_at_the_rigs_speed_is_not_taken_for_the_world():
    """The lead vehicle (synthetic street, a truck 8 m ahead at the rig's speed over a third of the image): unguided
    DIS measures the truck's small flow well and the world's poorly, and a largest-consensus RANSAC then sees the
    truck (measured: ~95 % of the no-prior inliers on it, each step ~0.3 of the true one). Guided, DIS measures the
    world, and every pair's motion is the rig's (measured: within 1.2 cm, no inlier on the truck)."""
    frames = render_sequence(11, 448, 128, seed=1, scene=make_following_scene(1, weave=0.0))
    estimator = EstimatorOptions(size="native").build()
    odometry = SequenceOdometry(estimator)  # as egomotion run chains them (a sparse guide at restarts)
    for index, (frame, following) in enumerate(zip(frames, frames[1:])):
        guide = odometry.guide(index, index + 1)
        motion = estimator.solve(estimator.measure(frame.left, frame.right, following.left, frame.camera, guide=guide))
        odometry.record(index, index + 1, motion)
        assert np.linalg.norm(motion.pose[:3, 3] - frame.pose[:3, 3]) < 0.05
        assert np.count_nonzero(motion.inlier_mask & frame.moving_mask) < 0.01 * np.count_nonzero(motion.inlier_mask)


def test_a_restart_whose_corners_give_no_pose_is_guided_by_the_previous_motion_not_taken_by_a_lead_vehicle():
    """The lead vehicle weaving 0.2 m (seed 1): the chain restarts at frame 8, where the renders' few corners give
    KLT + PnP no pose. Measured as if unguided, that pair was the truck's (0.95 m off, every inlier on it) and so was
    the chain up to frame 15; guided by the previous pair's motion it is the rig's (measured: 0.6 cm off, no inlier
    on the truck)."""
    frames = render_sequence(10, 448, 128, seed=1, scene=make_following_scene(1, weave=0.2))
    estimator = EstimatorOptions(size="native").build()
    start, following, camera = frames[8], frames[9], frames[8].camera
    prepared = estimator.prepare(start.left, start.right, camera)
    # the premise: this restart's sparse guide finds nothing (else the scene no longer tests the fallback)
    assert estimator.frontend.sparse_motion(prepared.frontend_state, following.left, camera,
                                            corners_only=True) is None
    fallback = _guide_after(estimator, frames[7].pose, 8)  # the previous pair's motion, as a run would have it
    assert fallback.prior is None and fallback.restart_fallback is not None
    motion = estimator.solve(estimator.measure(start.left, start.right, following.left, camera, prepared, fallback))
    assert np.linalg.norm(motion.pose[:3, 3] - start.pose[:3, 3]) < 0.05
    assert np.count_nonzero(motion.inlier_mask & start.moving_mask) < 0.01 * np.count_nonzero(motion.inlier_mask)


def test_a_first_pair_whose_corners_give_no_pose_is_guided_by_the_motion_the_images_agree_with():
    """The first pair of the lead-vehicle scene two frames apart (seed 0, ~1.8 m): KLT + PnP find no pose and there
    is no previous motion. Guided by the yaw search's rotation alone (``sparse_photometric_search=False``) DIS
    measured the truck's standstill (measured: 0.91 m of 1.77, every inlier on the truck, and the chain after it
    followed the truck to the restart); guided by the photometric search, the rig's motion (measured: 1.77 m, no
    inlier on the truck)."""
    frames = render_sequence(3, 448, 128, seed=0, scene=make_following_scene(0))
    start, following, camera = frames[0], frames[2], frames[0].camera
    truth = start.pose @ frames[1].pose
    results = {}
    for search in (False, True):
        estimator = Estimator(ClassicalFrontend(sparse_photometric_search=search), EstimatorConfig(size=None))
        prepared = estimator.prepare(start.left, start.right, camera)
        assert estimator.frontend.sparse_motion(prepared.frontend_state, following.left, camera,
                                                corners_only=True) is None  # the premise
        motion = estimator.solve(estimator.measure(start.left, start.right, following.left, camera, prepared))
        on_truck = np.count_nonzero(motion.inlier_mask & start.moving_mask) / np.count_nonzero(motion.inlier_mask)
        results[search] = (np.linalg.norm(motion.pose[:3, 3] - truth[:3, 3]), on_truck)
    assert results[False][0] > 0.5 and results[False][1] > 0.5  # the failure the search is for
    assert results[True][0] < 0.05 and results[True][1] < 0.01
