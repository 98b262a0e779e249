"""Exact SE(3) refinement: removes the motion field's first-order bias on exactly rendered rigid flow."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.camera import Camera
from egomotion.data.synthetic import SyntheticFrame, render_sequence
from egomotion.estimator import Estimator, EstimatorConfig
from egomotion.frontends.base import FrontendOutput
from egomotion.geometry import (ExactRefinementConfig, RansacConfig, ransac_motion_field, refine_pose_exact,
                                so3_exp, so3_log)


@pytest.fixture(scope="module")
def frames():
    return render_sequence(2, 448, 128, seed=0)


def _arrays(frame: SyntheticFrame):
    flow = np.ascontiguousarray(frame.flow.transpose(2, 0, 1), dtype=np.float32)
    return flow, frame.disparity.astype(np.float32), frame.flow_valid & frame.disparity_valid


def _errors(rotation: np.ndarray, translation: np.ndarray, frame: SyntheticFrame) -> tuple[float, float]:
    R, t = frame.pose[:3, :3], frame.pose[:3, 3]
    return float(np.linalg.norm(translation - t)), float(np.linalg.norm(so3_log(rotation.T @ R)))


def test_exact_refinement_removes_the_linear_bias_and_keeps_the_van_out(frames):
    for frame in frames:
        flow, disparity, valid = _arrays(frame)
        linear = ransac_motion_field(flow, disparity, frame.camera, valid=valid)
        assert linear.ok, linear.reason
        t_lin, r_lin = _errors(so3_exp(linear.w), linear.v, frame)
        # ~0.9 m per frame past structure 4-10 m away: the first-order model is off by centimetres
        assert t_lin > 0.02
        exact = refine_pose_exact(flow, disparity, linear.inlier_mask, frame.camera, so3_exp(linear.w), linear.v,
                                  ExactRefinementConfig(), valid=valid)
        assert exact.ok, exact.reason
        t_err, r_err = _errors(exact.rotation, exact.translation, frame)
        assert t_err < 1e-5 and r_err < 1e-6, (t_err, r_err, t_lin, r_lin)
        assert exact.rotation.dtype == np.float64 and exact.translation.shape == (3,)
        assert exact.rms_px < 0.05
        # re-selection with the exact model: the static world is in, the van is out
        moving = frame.moving_mask
        static = valid & ~moving
        assert float((exact.inlier_mask & static).sum()) > 0.97 * float(static.sum())
        outlier, van = valid & ~exact.inlier_mask, valid & moving
        assert float((outlier & van).sum()) / float((outlier | van).sum()) >= 0.9


def test_exact_refinement_is_robust_to_gross_outliers_and_noise(frames):
    frame = frames[0]
    flow, disparity, valid = _arrays(frame)
    rng = np.random.default_rng(0)
    flow = (flow + 0.2 * rng.standard_normal(flow.shape)).astype(np.float32)
    corrupt = rng.random(valid.shape) < 0.3
    flow = np.where(corrupt, flow + 6.0 + 20.0 * rng.random(flow.shape), flow).astype(np.float32)
    linear = ransac_motion_field(flow, disparity, frame.camera, valid=valid)
    assert linear.ok
    t_lin, _ = _errors(so3_exp(linear.w), linear.v, frame)
    for config in (ExactRefinementConfig(), ExactRefinementConfig(loss="cauchy", weighting="uniform"),
                   ExactRefinementConfig(reselect_threshold_px=None, max_points=3000)):
        exact = refine_pose_exact(flow, disparity, linear.inlier_mask, frame.camera, so3_exp(linear.w), linear.v,
                                  config, valid=valid)
        assert exact.ok, exact.reason
        t_err, r_err = _errors(exact.rotation, exact.translation, frame)
        assert t_err < t_lin / 10 and t_err < 5e-3 and r_err < 2e-4, (config, t_err, r_err, t_lin)
        assert float((exact.inlier_mask & corrupt).sum()) < 0.01 * float(corrupt.sum())



def test_levenberg_marquardt_stops_once_converged(frames):
    """At the optimum the cost change of a step is rounding noise; LM takes a step below the tolerance and stops
    instead of rejecting such steps again and again. Measured on these noisy frames: 16 iterations for the five
    rounds (first refinement + 4 re-selections) of each frame, against 27 and 18 when those steps were tested."""
    config = ExactRefinementConfig()
    for frame in frames:
        flow, disparity, valid = _arrays(frame)
        flow = (flow + 0.2 * np.random.default_rng(0).standard_normal(flow.shape)).astype(np.float32)
        linear = ransac_motion_field(flow, disparity, frame.camera, valid=valid)
        exact = refine_pose_exact(flow, disparity, linear.inlier_mask, frame.camera, so3_exp(linear.w), linear.v,
                                  config, valid=valid)
        assert exact.ok, exact.reason
        assert exact.iterations <= 4 * (1 + config.reselect_rounds), exact.iterations
        t_err, r_err = _errors(exact.rotation, exact.translation, frame)
        assert t_err < 5e-3 and r_err < 2e-4, (t_err, r_err)

def test_degenerate_input_keeps_the_initial_pose_with_a_reason(frames):
    frame = frames[0]
    flow, disparity, valid = _arrays(frame)
    R0, t0 = np.eye(3), np.array([0.0, 0.0, 1.0])
    cam = frame.camera
    cases = {
        "empty mask": (flow, disparity, np.zeros_like(valid), R0, t0),
        "NaN flow": (np.full_like(flow, np.nan), disparity, valid, R0, t0),
        "zero disparity": (flow, np.zeros_like(disparity), valid, R0, t0),
        "NaN initial pose": (flow, disparity, valid, R0, np.array([np.nan, 0.0, 1.0])),
    }
    for name, (f, d, m, R, t) in cases.items():
        result = refine_pose_exact(f, d, m, cam, R, t, ExactRefinementConfig())
        assert not result.ok and result.reason, name
        np.testing.assert_array_equal(result.rotation, R, err_msg=name)
        np.testing.assert_array_equal(result.translation, t, err_msg=name)
    with pytest.raises(ValueError, match="camera is"):
        refine_pose_exact(flow, disparity, valid, cam.scaled(224, 64), R0, t0)


class GroundTruthFrontend:
    """A front end that returns the synthetic ground truth (an oracle), to test the estimator's geometry."""

    name = "ground-truth"
    model_id = "synthetic"

    def __init__(self, frame: SyntheticFrame) -> None:
        self.frame = frame

    def predict(self, left_t, right_t, left_t1, camera: Camera) -> FrontendOutput:
        f = self.frame
        return FrontendOutput(flow=f.flow, disparity=f.disparity, flow_valid=f.flow_valid,
                              disparity_valid=f.disparity_valid)


def test_estimator_uses_exact_refinement_by_default_and_linear_only_skips_it(frames):
    frame, next_frame = frames
    frontend = GroundTruthFrontend(frame)
    exact = Estimator(frontend, EstimatorConfig(size=None)).step(frame.left, frame.right, next_frame.left, frame.camera)
    linear = Estimator(frontend, EstimatorConfig(size=None, linear_only=True)).step(
        frame.left, frame.right, next_frame.left, frame.camera)
    assert exact.ok and linear.ok
    t_exact = np.linalg.norm(exact.pose[:3, 3] - frame.pose[:3, 3])
    t_linear = np.linalg.norm(linear.pose[:3, 3] - frame.pose[:3, 3])
    assert t_exact < 1e-5 < 0.02 < t_linear
    assert "exact" in exact.timings_ms and "exact" not in linear.timings_ms
    assert exact.inlier_mask.shape == (128, 448)


def test_ransac_threshold_config_reaches_the_estimator_result(frames):
    # A stricter RANSAC threshold keeps fewer linear inliers; exact re-selection still recovers them.
    frame = frames[0]
    flow, disparity, valid = _arrays(frame)
    strict = ransac_motion_field(flow, disparity, frame.camera, valid=valid, config=RansacConfig(threshold_px=0.3))
    loose = ransac_motion_field(flow, disparity, frame.camera, valid=valid, config=RansacConfig(threshold_px=1.0))
    assert strict.ok and loose.ok and strict.num_inliers < loose.num_inliers
    exact = refine_pose_exact(flow, disparity, strict.inlier_mask, frame.camera, so3_exp(strict.w), strict.v,
                              valid=valid)
    assert exact.ok and exact.num_inliers > loose.num_inliers


def test_a_guide_pose_that_fits_clearly_more_pixels_is_the_refinements_start():
    """Behind a truck at the rig's speed, a start on the truck (its motion, its pixels as inliers) stays on the
    truck; offered the rig's motion as another start, the refinement takes it: it fits the world, most pixels."""
    from egomotion.data.synthetic import make_following_scene

    frame = render_sequence(1, 448, 128, seed=0, scene=make_following_scene(0))[0]
    flow, disparity, valid = _arrays(frame)
    on_truck = np.linalg.inv(frame.object_motion) @ frame.pose  # the pose under which the truck's points stand
    truck = valid & frame.moving_mask
    args = (flow, disparity, truck, frame.camera, on_truck[:3, :3], on_truck[:3, 3])
    stays = refine_pose_exact(*args, ExactRefinementConfig(start_margin=None), valid=valid, starts=(frame.pose,))
    assert _errors(stays.rotation, stays.translation, frame)[0] > 0.5  # the truck's ~0 m against the rig's 0.9 m
    guided = refine_pose_exact(*args, ExactRefinementConfig(start_margin=0.05), valid=valid, starts=(frame.pose,))
    t_err, r_err = _errors(guided.rotation, guided.translation, frame)
    assert guided.ok and t_err < 1e-4 and r_err < 1e-5
    assert float((guided.inlier_mask & frame.moving_mask).sum()) < 0.05 * float(truck.sum())
    # a start that fits no more than the given pose changes nothing
    again = refine_pose_exact(*args, ExactRefinementConfig(start_margin=0.05), valid=valid, starts=(on_truck,))
    np.testing.assert_array_equal(again.translation, stays.translation)
    with pytest.raises(ValueError, match="start_margin"):
        ExactRefinementConfig(start_margin=-1.0)
