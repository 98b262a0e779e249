"""Inlier refit: exact recovery, float32 stability at training size, masking, gradients."""
from __future__ import annotations

import torch

from egomotion.camera import Camera
from egomotion.geometry import flow_from_disparity, refit_motion

KITTI_448 = Camera(fx=259.5, fy=244.7, cx=218.9, cy=62.7, baseline=0.537, width=448, height=128)


def _scene(batch: int, cam: Camera, seed: int = 0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    depth = 3.0 + 50.0 * torch.rand(batch, 1, cam.height, cam.width, generator=g, dtype=torch.float64)
    disparity = cam.fx * cam.baseline / depth
    v = torch.tensor([[0.05, -0.02, 1.1]], dtype=torch.float64) + 0.05 * torch.randn(batch, 3, generator=g, dtype=torch.float64)
    w = torch.tensor([[0.004, -0.015, 0.002]], dtype=torch.float64) + 0.002 * torch.randn(batch, 3, generator=g, dtype=torch.float64)
    flow = flow_from_disparity(disparity, v, w, cam)
    return flow.to(dtype), disparity.to(dtype), v, w


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a.double() - b) .norm(dim=1) / b.norm(dim=1)).max())


def test_refit_recovers_the_motion_on_the_mask_despite_outliers_and_nan_outside():
    flow, disparity, v, w = _scene(2, KITTI_448)
    g = torch.Generator().manual_seed(1)
    outliers = torch.rand(2, 1, 128, 448, generator=g) < 0.4
    flow = torch.where(outliers, flow + 25.0, flow)
    flow[:, :, :5] = float("nan")  # garbage outside the mask must not leak
    mask = ~outliers
    mask[:, :, :5] = False
    v_est, w_est = refit_motion(flow, disparity, mask, KITTI_448)
    assert _rel(v_est, v) < 1e-9 and _rel(w_est, w) < 1e-9


def test_refit_float32_at_training_size_is_accurate():
    # The trainer's case: batch 4 at 128x448 in float32, from (B, 5) intrinsics.
    flow, disparity, v, w = _scene(4, KITTI_448, seed=2, dtype=torch.float32)
    g = torch.Generator().manual_seed(3)
    flow = flow + 0.3 * torch.randn(flow.shape, generator=g)  # flow noise, 0.3 px
    k = torch.tensor([KITTI_448.fx, KITTI_448.fy, KITTI_448.cx, KITTI_448.cy, KITTI_448.baseline]).expand(4, 5)
    mask = torch.ones(4, 1, 128, 448, dtype=torch.bool)
    v_est, w_est = refit_motion(flow, disparity, mask, k)
    assert v_est.dtype == torch.float32
    # float64 on the same noisy input gives the reference least-squares solution
    v_ref, w_ref = refit_motion(flow.double(), disparity.double(), mask, k.double())
    assert _rel(v_est, v_ref) < 1e-5 and _rel(w_est, w_ref) < 1e-5
    assert _rel(v_ref, v) < 5e-3 and _rel(w_ref, w) < 5e-3


def test_float_weights_match_a_bool_mask_and_empty_mask_is_finite():
    flow, disparity, _, _ = _scene(1, KITTI_448.scaled(64, 32), seed=4)
    cam = KITTI_448.scaled(64, 32)
    mask = torch.rand(1, 1, 32, 64, generator=torch.Generator().manual_seed(5)) < 0.5
    a = refit_motion(flow, disparity, mask, cam)
    b = refit_motion(flow, disparity, mask.double(), cam)
    torch.testing.assert_close(a, b)
    v0, w0 = refit_motion(flow, disparity, torch.zeros_like(mask), cam)
    assert torch.count_nonzero(v0) == 0 and torch.count_nonzero(w0) == 0


def test_refit_gradcheck_wrt_flow_and_disparity():
    cam = Camera(fx=60.0, fy=55.0, cx=3.1, cy=2.4, baseline=0.5, width=7, height=5)
    flow, disparity, _, _ = _scene(2, cam, seed=6)
    g = torch.Generator().manual_seed(7)
    flow = (flow + 0.2 * torch.randn(flow.shape, generator=g, dtype=torch.float64)).requires_grad_(True)
    disparity = disparity.requires_grad_(True)
    mask = torch.rand(2, 1, 5, 7, generator=g) < 0.8
    assert int(mask.sum(dim=(1, 2, 3)).min()) >= 6

    def fn(f, d):
        v, w = refit_motion(f, d, mask, cam)
        return torch.cat((v, w), dim=1)

    assert torch.autograd.gradcheck(fn, (flow, disparity))
    # the mask is fixed: pixels outside it get exactly zero gradient
    fn(flow, disparity).sum().backward()
    assert torch.count_nonzero(flow.grad * (~mask)) == 0
    assert torch.count_nonzero(disparity.grad * (~mask)) == 0


def test_per_sample_intrinsics_match_separate_refits():
    cams = [KITTI_448.scaled(96, 32), Camera(fx=90.0, fy=80.0, cx=50.0, cy=14.0, baseline=0.3, width=96, height=32)]
    flows, disps, truths = [], [], []
    for i, cam in enumerate(cams):
        flow, disparity, v, w = _scene(1, cam, seed=10 + i)
        flows.append(flow), disps.append(disparity), truths.append((v, w))
    k = torch.tensor([[c.fx, c.fy, c.cx, c.cy, c.baseline] for c in cams], dtype=torch.float64)
    mask = torch.ones(2, 1, 32, 96, dtype=torch.bool)
    v_est, w_est = refit_motion(torch.cat(flows), torch.cat(disps), mask, k)
    for i, cam in enumerate(cams):
        v_one, w_one = refit_motion(flows[i], disps[i], mask[:1], cam)
        torch.testing.assert_close(v_est[i:i + 1], v_one)
        torch.testing.assert_close(w_est[i:i + 1], w_one)
        assert _rel(v_one, truths[i][0]) < 1e-9 and _rel(w_one, truths[i][1]) < 1e-9
