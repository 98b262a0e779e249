"""The exact refinement's symmetric disparity: frame t+1's disparity at each inlier's flow end point as a third
residual (predicted fx b / Z' against the observed one), on exactly rendered frames."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.data.synthetic import SyntheticFrame, render_sequence
from egomotion.geometry import ExactRefinementConfig, ransac_motion_field, refine_pose_exact, so3_exp, so3_log
from egomotion.geometry.exact import _Problem, _SymmetricNoise


@pytest.fixture(scope="module")
def frames():
    return render_sequence(4, 448, 128, seed=0)


def _noisy_pair(frame: SyntheticFrame, seed: int, disparity_noise: float = 0.5, flow_noise: float = 0.3):
    """The pair's flow and t disparity with Gaussian noise, and its valid pixels."""
    rng = np.random.default_rng(seed)
    flow = np.ascontiguousarray(frame.flow.transpose(2, 0, 1), dtype=np.float32)
    flow = (flow + flow_noise * rng.standard_normal(flow.shape)).astype(np.float32)
    disparity = (frame.disparity + disparity_noise * rng.standard_normal(frame.disparity.shape)).astype(np.float32)
    valid = frame.flow_valid & frame.disparity_valid & (disparity > 0)
    return flow, disparity, valid


def _errors(result, frame: SyntheticFrame) -> tuple[float, float]:
    R, t = frame.pose[:3, :3], frame.pose[:3, 3]
    return float(np.linalg.norm(result.translation - t)), float(np.linalg.norm(so3_log(result.rotation.T @ R)))


def _problem(frame: SyntheticFrame, following: SyntheticFrame, count: int = 300) -> _Problem:
    """A float64 problem of ``count`` valid pixels of ``frame`` with ``following``'s disparity as the t+1 map."""
    valid = frame.flow_valid & frame.disparity_valid
    index = np.flatnonzero(valid.reshape(-1))[::97][:count]
    width = frame.camera.width
    flow = frame.flow.reshape(-1, 2)
    t1 = np.where(following.disparity_valid, following.disparity, np.nan).astype(np.float32)
    base = _Problem(frame.camera, (index % width).astype(np.float64), (index // width).astype(np.float64),
                    frame.disparity.reshape(-1)[index].astype(np.float64), flow[index, 0].astype(np.float64),
                    flow[index, 1].astype(np.float64), t1)
    return base.subset(np.arange(index.shape[0]))


def test_the_disparity_residuals_jacobian_matches_finite_differences(frames):
    problem = _problem(frames[0], frames[1])
    assert problem.t1_at.shape[0] > 100
    rng = np.random.default_rng(3)
    Rp, tp = so3_exp(0.02 * rng.standard_normal(3)), np.array([0.05, -0.02, -0.9])

    def residuals(delta: np.ndarray) -> np.ndarray:  # the left perturbation X' <- exp([phi]x) X' + rho
        dR = so3_exp(delta[3:])
        _, _, _, _, iz = problem.residuals(problem.transform(dR @ Rp, dR @ tp + delta[:3]))
        return problem.disparity_residuals(iz)

    _, _, xn, yn, iz = problem.residuals(problem.transform(Rp, tp))
    analytic = problem.disparity_jacobian(xn, yn, iz)
    step = 1e-6
    numeric = np.stack([(residuals(step * e) - residuals(-step * e)) / (2 * step) for e in np.eye(6)])
    scale = np.abs(analytic).max()
    np.testing.assert_allclose(analytic, numeric, atol=1e-6 * scale, rtol=1e-5)
    assert np.abs(analytic[3:5]).max() > 0.1 * scale  # the rotation columns are tested, not only zeros


def test_the_three_residuals_are_whitened_by_their_joint_covariance(frames):
    """m^2 = sigma_f^2 r^T C^-1 r, C = diag(sf^2, sf^2, s1^2) + sd^2 a a^T (the shared error of frame t's
    disparity), against an explicit inverse."""
    problem = _problem(frames[0], frames[1], count=40)
    config = ExactRefinementConfig(flow_noise_px=0.4, disparity_noise_px=0.7, symmetric_noise_px=0.9)
    Rp, tp = np.eye(3), np.array([0.0, 0.0, -0.9])
    noise = _SymmetricNoise.of(problem, Rp, tp, config)
    rng = np.random.default_rng(0)
    at = problem.t1_at
    ru, rv, rd = rng.standard_normal((3, at.shape[0]))
    # a = d(ru, rv, rd)/dd by finite differences of frame t's disparity
    step = 1e-6
    moved = object.__new__(_Problem)
    moved.__dict__.update(problem.__dict__)
    moved.X = problem.X * (problem.d / (problem.d + step))
    ru0, rv0, _, _, iz0 = problem.residuals(problem.transform(Rp, tp))
    ru1, rv1, _, _, iz1 = moved.residuals(moved.transform(Rp, tp))
    a = np.stack(((ru1 - ru0)[at], (rv1 - rv0)[at], (problem.fb * (iz1 - iz0))[at])) / step
    sf2, sd2, s12 = config.flow_noise_px ** 2, config.disparity_noise_px ** 2, config.symmetric_noise_px ** 2
    expected = []
    for i in range(at.shape[0]):
        C = np.diag([sf2, sf2, s12]) + sd2 * np.outer(a[:, i], a[:, i])
        r = np.array([ru[i], rv[i], rd[i]])
        expected.append(sf2 * r @ np.linalg.solve(C, r))
    np.testing.assert_allclose(noise.squared(ru, rv, rd), expected, rtol=1e-5)


def test_without_a_t1_disparity_the_refinement_is_exactly_the_current_one(frames):
    frame, following = frames[0], frames[1]
    flow, disparity, valid = _noisy_pair(frame, seed=0)
    linear = ransac_motion_field(flow, disparity, frame.camera, valid=valid)
    assert linear.ok
    args = (flow, disparity, linear.inlier_mask, frame.camera, so3_exp(linear.w), linear.v)
    plain = refine_pose_exact(*args, ExactRefinementConfig(), valid=valid)
    symmetric = ExactRefinementConfig(symmetric_disparity=True)
    for name, result in {
        "no t+1 map": refine_pose_exact(*args, symmetric, valid=valid),
        "setting off": refine_pose_exact(*args, ExactRefinementConfig(), valid=valid,
                                         disparity_t1=following.disparity, valid_t1=following.disparity_valid),
        "nothing valid at t+1": refine_pose_exact(*args, symmetric, valid=valid, disparity_t1=following.disparity,
                                                  valid_t1=np.zeros_like(valid)),
    }.items():
        assert result.ok, name
        np.testing.assert_array_equal(result.rotation, plain.rotation, err_msg=name)
        np.testing.assert_array_equal(result.translation, plain.translation, err_msg=name)
        np.testing.assert_array_equal(result.inlier_mask, plain.inlier_mask, err_msg=name)
        assert result.iterations == plain.iterations and result.rms_px == plain.rms_px, name


def test_an_exact_t1_disparity_recovers_the_pose_better(frames):
    """Frame t's disparity and the flow noisy, frame t+1's exact: the translation is recovered better with it, over
    three pairs and four noise draws, and the rotation about as well (measured: mean translation error 2.23 ->
    1.53 mm, rotation 101 -> 112 urad)."""
    errors: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
    for frame, following in zip(frames, frames[1:]):
        for seed in range(4):
            flow, disparity, valid = _noisy_pair(frame, seed)
            linear = ransac_motion_field(flow, disparity, frame.camera, valid=valid)
            assert linear.ok
            for symmetric in (False, True):
                result = refine_pose_exact(flow, disparity, linear.inlier_mask, frame.camera, so3_exp(linear.w),
                                           linear.v, ExactRefinementConfig(symmetric_disparity=symmetric),
                                           valid=valid, disparity_t1=following.disparity,
                                           valid_t1=following.disparity_valid)
                assert result.ok, result.reason
                errors[symmetric].append(_errors(result, frame))
    before, after = np.mean(errors[False], axis=0), np.mean(errors[True], axis=0)
    assert after[0] < 0.8 * before[0] and after[1] < 1.2 * before[1], (before, after)


def test_noise_free_frames_give_the_exact_pose_with_the_t1_disparity(frames):
    """Exact flow and both disparities: the third residual is zero at the true pose but where the flow's end point
    shows a nearer surface at t+1 (an occlusion: the disparity there is another point's), whose few points, robustly
    weighted, keep the pose within 0.03 mm and 2 urad of the truth (measured; 0.4 mm when bilinear samples across
    depth edges were not refused)."""
    frame, following = frames[0], frames[1]
    flow, disparity, valid = _noisy_pair(frame, 0, disparity_noise=0.0, flow_noise=0.0)
    linear = ransac_motion_field(flow, disparity, frame.camera, valid=valid)
    result = refine_pose_exact(flow, disparity, linear.inlier_mask, frame.camera, so3_exp(linear.w), linear.v,
                               ExactRefinementConfig(symmetric_disparity=True), valid=valid,
                               disparity_t1=following.disparity, valid_t1=following.disparity_valid)
    assert result.ok
    t_err, r_err = _errors(result, frame)
    assert t_err < 1e-4 and r_err < 1e-5, (t_err, r_err)
