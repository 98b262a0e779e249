"""3-point RANSAC on the motion field: recovery under outliers, moving-object rejection, degenerate input, seeding."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from egomotion.data.synthetic import render_sequence
from egomotion.geometry import RansacConfig, flow_from_disparity, ransac_motion_field, refit_motion, so3_log


@pytest.fixture(scope="module")
def frame():
    return render_sequence(1, 448, 128, seed=3)[0]


def _model_flow_scene(frame, outlier_fraction=0.3, noise_px=0.0, seed=0):
    """Flow that follows the motion-field model exactly: GT disparity and GT (v, w) on the static world,
    a different (v, w) on the moving van, plus gross outliers and optional Gaussian noise."""
    cam = frame.camera
    disparity = torch.from_numpy(frame.disparity).double()
    valid = torch.from_numpy(frame.disparity > 0)
    v = torch.from_numpy(frame.pose[:3, 3]).double()
    w = torch.from_numpy(so3_log(frame.pose[:3, :3]))
    v_obj = v + torch.tensor([0.45, 0.05, 0.5], dtype=torch.float64)
    w_obj = w + torch.tensor([0.0, 0.03, 0.0], dtype=torch.float64)
    flow = flow_from_disparity(disparity[None, None], v[None], w[None], cam)[0]
    flow_obj = flow_from_disparity(disparity[None, None], v_obj[None], w_obj[None], cam)[0]
    moving = torch.from_numpy(frame.moving_mask)
    flow = torch.where(moving, flow_obj, flow)
    g = torch.Generator().manual_seed(seed)
    injected = (torch.rand(valid.shape, generator=g) < outlier_fraction) & valid
    angle = torch.rand(valid.shape, generator=g, dtype=torch.float64) * 2 * np.pi
    size = 4.0 + 26.0 * torch.rand(valid.shape, generator=g, dtype=torch.float64)  # 4-30 px: gross
    gross = torch.stack((size * torch.cos(angle), size * torch.sin(angle)))
    flow = torch.where(injected, flow + gross, flow)
    flow = flow + noise_px * torch.randn(flow.shape, generator=g, dtype=torch.float64)
    return (flow.float().numpy(), disparity.float().numpy(), valid.numpy(), v.numpy(), w.numpy(), moving.numpy(),
            injected.numpy())


def _relative(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def test_recovers_motion_with_30_percent_outliers_and_rejects_the_moving_object(frame):
    flow, disparity, valid, v, w, moving, injected = _model_flow_scene(frame)
    assert 0.03 < float(moving.mean()) < 0.3  # the van is a sizeable part of the image
    result = ransac_motion_field(flow, disparity, frame.camera, valid=valid, config=RansacConfig())
    assert result.ok, result.reason
    assert _relative(result.v, v) < 1e-3, (result.v, v)
    assert _relative(result.w, w) < 1e-3, (result.w, w)
    assert result.v.dtype == np.float64 and result.inlier_mask.shape == (128, 448)
    assert result.inlier_mask.dtype == bool
    # Outliers among the pixels we did not corrupt on purpose are the moving van.
    clean = valid & ~injected
    outlier = clean & ~result.inlier_mask
    van = clean & moving
    iou = float((outlier & van).sum()) / float((outlier | van).sum())
    assert iou >= 0.9, iou
    # and nearly every injected gross outlier is rejected
    assert float((result.inlier_mask & injected).sum()) < 0.002 * float(injected.sum())
    assert result.num_valid == int(valid.sum())
    assert result.num_inliers == int(result.inlier_mask.sum())


def test_with_flow_noise_ransac_is_as_good_as_the_ideal_inlier_set(frame):
    # 0.3 px noise: no estimator reaches 1e-3 here; compare with least squares on the true static pixels.
    flow, disparity, valid, v, w, moving, injected = _model_flow_scene(frame, noise_px=0.3, seed=5)
    ideal = torch.from_numpy(valid & ~injected & ~moving)[None, None]
    v_ideal, w_ideal = refit_motion(torch.from_numpy(flow)[None].double(), torch.from_numpy(disparity)[None, None].double(),
                                    ideal, frame.camera)
    result = ransac_motion_field(flow, disparity, frame.camera, valid=valid)
    assert result.ok, result.reason
    assert _relative(result.v, v) < 2 * _relative(v_ideal[0], v) + 1e-3
    assert _relative(result.w, w) < 2 * _relative(w_ideal[0], w) + 1e-3
    assert _relative(result.v, v) < 0.01 and _relative(result.w, w) < 0.05


def test_subsampled_search_and_msac_still_recover_and_mask_every_pixel(frame):
    flow, disparity, valid, v, w, moving, injected = _model_flow_scene(frame, seed=1)
    for config in (RansacConfig(max_points=5000), RansacConfig(scoring="msac", hypotheses=60)):
        result = ransac_motion_field(flow, disparity, frame.camera, valid=valid, config=config)
        assert result.ok, result.reason
        assert _relative(result.v, v) < 1e-3 and _relative(result.w, w) < 1e-3
        # the inlier mask covers the whole image, not only the 5000 searched pixels
        assert result.num_inliers > 0.6 * float(valid.sum())


def test_testing_only_the_searched_points_keeps_the_estimate(frame):
    """test_all_points=False (what the estimator asks for before exact refinement): the same hypotheses and
    best motion, and a mask that holds only inliers among the searched points."""
    flow, disparity, valid, v, w, moving, injected = _model_flow_scene(frame, seed=1)
    everywhere = ransac_motion_field(flow, disparity, frame.camera, valid=valid,
                                     config=RansacConfig(max_points=5000, refit_iterations=0))
    searched = ransac_motion_field(flow, disparity, frame.camera, valid=valid,
                                   config=RansacConfig(max_points=5000, refit_iterations=0, test_all_points=False))
    assert searched.ok and everywhere.ok
    assert np.array_equal(searched.v, everywhere.v) and np.array_equal(searched.w, everywhere.w)
    assert 0.6 * 5000 * 0.7 < searched.num_inliers <= 5000 < everywhere.num_inliers
    assert bool((searched.inlier_mask <= everywhere.inlier_mask).all())  # a subset of the full test


def test_seeded_ransac_is_deterministic(frame):
    flow, disparity, valid, *_ = _model_flow_scene(frame, outlier_fraction=0.5, noise_px=0.3, seed=2)
    config = RansacConfig(hypotheses=20, seed=123, refit_iterations=0)
    a = ransac_motion_field(flow, disparity, frame.camera, valid=valid, config=config)
    b = ransac_motion_field(flow, disparity, frame.camera, valid=valid, config=config)
    assert a.ok and b.ok
    assert np.array_equal(a.v, b.v) and np.array_equal(a.w, b.w) and np.array_equal(a.inlier_mask, b.inlier_mask)
    # a different seed draws different samples: with only 20 hypotheses and no refit the winner differs
    others = [ransac_motion_field(flow, disparity, frame.camera, valid=valid,
                                  config=RansacConfig(hypotheses=20, seed=s, refit_iterations=0)) for s in (1, 2, 3)]
    assert any(not np.array_equal(o.v, a.v) for o in others)


def test_degenerate_inputs_give_no_estimate_with_a_reason(frame):
    cam = frame.camera
    h, w = 128, 448
    cases = {
        "all-invalid disparity": (torch.randn(2, h, w), torch.zeros(h, w), None),
        "constant flow, zero disparity": (torch.full((2, h, w), 3.0), torch.zeros(h, w), None),
        "NaN flow": (torch.full((2, h, w), float("nan")), torch.full((h, w), 10.0), None),
        "negative disparity": (torch.randn(2, h, w), torch.full((h, w), -5.0), None),
        "empty valid mask": (torch.randn(2, h, w), torch.full((h, w), 10.0), torch.zeros(h, w, dtype=torch.bool)),
        "three valid pixels": (torch.randn(2, h, w), torch.where(torch.arange(h * w).view(h, w) < 3, 10.0, 0.0), None),
    }
    for name, (flow, disparity, valid) in cases.items():
        result = ransac_motion_field(flow, disparity, cam, valid=valid)
        assert not result.ok, name
        assert result.reason and "valid pixels" in result.reason, (name, result.reason)
        assert np.isfinite(result.v).all() and np.isfinite(result.w).all()
        assert not result.inlier_mask.any()


def test_all_samples_degenerate_or_no_consensus_is_reported(frame):
    cam = frame.camera
    h, w = 128, 448
    # Valid pixels all on one image column with equal disparity: every 3-point system is singular.
    disparity = torch.zeros(h, w)
    disparity[:, 100] = 10.0
    result = ransac_motion_field(torch.randn(2, h, w), disparity, cam, config=RansacConfig(min_valid_points=10))
    assert not result.ok and "degenerate" in result.reason
    # Pure noise flow: no rigid motion explains it, the best hypothesis has too few inliers.
    g = torch.Generator().manual_seed(0)
    noise = 200.0 * torch.randn(2, h, w, generator=g)
    result = ransac_motion_field(noise, 5.0 + 30.0 * torch.rand(h, w, generator=g), cam,
                                 config=RansacConfig(min_inliers=500))
    assert not result.ok and "inliers" in result.reason
    assert np.isfinite(result.v).all()


def test_partial_nan_is_excluded_not_fatal(frame):
    flow, disparity, valid, v, w, *_ = _model_flow_scene(frame, outlier_fraction=0.0, seed=4)
    flow[:, :40] = float("nan")
    disparity[100:, :] = float("nan")
    result = ransac_motion_field(flow, disparity, frame.camera, valid=valid)
    assert result.ok, result.reason
    assert _relative(result.v, v) < 1e-3
    assert not result.inlier_mask[:40].any() and not result.inlier_mask[100:].any()


def test_torch_tensors_are_taken_as_arrays(frame):
    """Training hands RANSAC CPU tensors: they are read as arrays, with the same answer."""
    flow, disparity, valid, v, w, *_ = _model_flow_scene(frame, seed=6)
    as_arrays = ransac_motion_field(flow, disparity, frame.camera, valid=valid)
    as_tensors = ransac_motion_field(torch.from_numpy(flow), torch.from_numpy(disparity), frame.camera,
                                     valid=torch.from_numpy(valid))
    assert as_arrays.ok and np.array_equal(as_arrays.v, as_tensors.v)
    assert np.array_equal(as_arrays.inlier_mask, as_tensors.inlier_mask)


def test_bad_shapes_raise_clear_errors(frame):
    cam = frame.camera
    with pytest.raises(ValueError, match="flow must be"):
        ransac_motion_field(torch.zeros(128, 448, 2), torch.zeros(128, 448), cam)
    with pytest.raises(ValueError, match="disparity must be"):
        ransac_motion_field(torch.zeros(2, 128, 448), torch.zeros(1, 128, 448), cam)
    with pytest.raises(ValueError, match="camera is"):
        ransac_motion_field(torch.zeros(2, 64, 224), torch.zeros(64, 224), cam)
    with pytest.raises(ValueError, match="flow must be an array"):
        ransac_motion_field("not an image", np.zeros((128, 448)), cam)
    with pytest.raises(ValueError, match=r"valid must be \(128, 448\)"):
        ransac_motion_field(np.zeros((2, 128, 448)), np.zeros((128, 448)), cam, valid=np.ones((128, 447), bool))
    with pytest.raises(ValueError, match="hypotheses"):
        RansacConfig(hypotheses=0)
