"""Motion field: conventions against exact rigid motion, forward/inverse consistency, guards, gradients; SO(3)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from egomotion.camera import Camera
from egomotion.geometry import disparity_from_flow, flow_from_disparity, so3_exp, so3_log

CAM = Camera(fx=259.5, fy=244.7, cx=218.9, cy=62.7, baseline=0.537, width=40, height=24)  # fx != fy on purpose


def _random_scene(batch: int, height: int, width: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    depth = 4.0 + 60.0 * torch.rand(batch, 1, height, width, generator=g, dtype=torch.float64)
    disparity = CAM.fx * CAM.baseline / depth
    v = torch.randn(batch, 3, generator=g, dtype=torch.float64) * torch.tensor([0.2, 0.05, 1.0], dtype=torch.float64)
    w = torch.randn(batch, 3, generator=g, dtype=torch.float64) * 0.02
    return disparity, v, w


def _exact_rigid_flow(disparity: torch.Tensor, R: torch.Tensor, t: torch.Tensor, cam: Camera) -> torch.Tensor:
    """Flow of static points for T(t->t+1) = [R | t]: X' = R^T (X - t), written independently of the package."""
    _, _, h, w = disparity.shape
    u = torch.arange(w, dtype=torch.float64).view(1, w).expand(h, w)
    v = torch.arange(h, dtype=torch.float64).view(h, 1).expand(h, w)
    z = cam.fx * cam.baseline / disparity[0, 0]
    X = torch.stack(((u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z), dim=-1)
    Xp = (X - t) @ R  # row-wise R^T (X - t)
    return torch.stack((cam.fx * Xp[..., 0] / Xp[..., 2] + cam.cx - u, cam.fy * Xp[..., 1] / Xp[..., 2] + cam.cy - v))


def test_motion_field_is_the_first_order_expansion_of_rigid_motion():
    # Signs and the fx/fy scaling of both rows are pinned by the exact reprojection: the relative
    # difference must shrink linearly with the motion (second-order remainder).
    disparity, v, w = _random_scene(1, CAM.height, CAM.width)
    errors = []
    for scale in (1e-2, 1e-3, 1e-4):
        exact = _exact_rigid_flow(disparity, torch.from_numpy(so3_exp((w[0] * scale).numpy())), v[0] * scale, CAM)
        model = flow_from_disparity(disparity, v * scale, w * scale, CAM)[0]
        errors.append(float((exact - model).abs().max() / model.abs().max()))
    assert errors[2] < 1e-4
    assert errors[0] / errors[1] == pytest.approx(10.0, rel=0.2)
    assert errors[1] / errors[2] == pytest.approx(10.0, rel=0.2)


def test_forward_and_inverse_invert_each_other():
    disparity, v, w = _random_scene(3, CAM.height, CAM.width, seed=1)
    k = torch.tensor([[CAM.fx, CAM.fy, CAM.cx, CAM.cy, CAM.baseline]] * 3, dtype=torch.float64)
    flow = flow_from_disparity(disparity, v, w, k)
    back, observable = disparity_from_flow(flow, v, w, k, return_valid=True)
    assert observable.float().mean() > 0.99
    torch.testing.assert_close(back[observable], disparity[observable], rtol=1e-9, atol=1e-9)
    # and the other way: the flow of the recovered disparity is the flow we started from
    torch.testing.assert_close(flow_from_disparity(back, v, w, k), flow, rtol=1e-9, atol=1e-7)


def test_camera_and_tensor_intrinsics_agree_and_fx_fy_scale_the_rows():
    disparity, v, w = _random_scene(2, CAM.height, CAM.width, seed=2)
    k = torch.tensor([CAM.fx, CAM.fy, CAM.cx, CAM.cy, CAM.baseline], dtype=torch.float64).expand(2, 5)
    a = flow_from_disparity(disparity, v, w, CAM)
    b = flow_from_disparity(disparity, v, w, k)
    torch.testing.assert_close(a, b)
    # pure rotation about y: u-flow = -fx (1 + x^2) wy and v-flow = -fy x y wy (B's middle column, rows scaled by fx, fy)
    wy = torch.tensor([[0.0, 0.01, 0.0]], dtype=torch.float64)
    flow = flow_from_disparity(disparity[:1], torch.zeros(1, 3, dtype=torch.float64), wy, CAM)[0]
    x = ((torch.arange(CAM.width, dtype=torch.float64) - CAM.cx) / CAM.fx).view(1, -1)
    y = ((torch.arange(CAM.height, dtype=torch.float64) - CAM.cy) / CAM.fy).view(-1, 1)
    torch.testing.assert_close(flow[0], (-CAM.fx * (1 + x * x) * 0.01).expand(CAM.height, -1))
    torch.testing.assert_close(flow[1], -CAM.fy * x * y * 0.01)
    # pure lateral translation: u-flow = -D vx / b (no fy/fx factor), v-flow = -(fy/fx) D vy / b
    vxy = torch.tensor([[0.3, 0.2, 0.0]], dtype=torch.float64)
    flow = flow_from_disparity(disparity[:1], vxy, torch.zeros(1, 3, dtype=torch.float64), CAM)[0]
    torch.testing.assert_close(flow[0], -disparity[0, 0] * 0.3 / CAM.baseline)
    torch.testing.assert_close(flow[1], -(CAM.fy / CAM.fx) * disparity[0, 0] * 0.2 / CAM.baseline)


def test_focus_of_expansion_gives_zero_not_nan_and_finite_gradients():
    cam = Camera(fx=100.0, fy=100.0, cx=10.0, cy=8.0, baseline=0.5, width=21, height=17)
    disparity = torch.full((1, 1, 17, 21), 5.0, dtype=torch.float64)
    v = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)  # FOE exactly at the principal point pixel (10, 8)
    w = torch.zeros(1, 3, dtype=torch.float64)
    flow = flow_from_disparity(disparity, v, w, cam).requires_grad_(True)
    vv = v.clone().requires_grad_(True)
    back, observable = disparity_from_flow(flow, vv, w, cam, return_valid=True)
    assert not bool(observable[0, 0, 8, 10])
    assert float(back.detach()[0, 0, 8, 10]) == 0.0
    assert torch.isfinite(back).all()
    back.sum().backward()
    assert torch.isfinite(flow.grad).all() and torch.isfinite(vv.grad).all()
    # zero translation: nothing is observable, everything is 0
    zero = disparity_from_flow(flow.detach(), torch.zeros(1, 3, dtype=torch.float64), w, cam)
    assert torch.count_nonzero(zero) == 0


def test_motion_field_gradcheck():
    disparity, v, w = _random_scene(2, 4, 5, seed=3)
    cam = Camera(fx=50.0, fy=45.0, cx=2.0, cy=1.5, baseline=0.5, width=5, height=4)
    flow = flow_from_disparity(disparity, v, w, cam).detach()
    inputs = (disparity.requires_grad_(True), v.requires_grad_(True), w.requires_grad_(True))
    assert torch.autograd.gradcheck(lambda d, a, b: flow_from_disparity(d, a, b, cam), inputs)
    flow.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f, a, b: disparity_from_flow(f, a, b, cam), (flow, inputs[1], inputs[2]))


def test_wrong_shapes_and_camera_size_are_rejected():
    disparity, v, w = _random_scene(1, 5, 6)
    with pytest.raises(ValueError, match="camera is 40x24"):
        flow_from_disparity(disparity, v, w, CAM)
    with pytest.raises(ValueError, match="disparity must be"):
        flow_from_disparity(disparity[:, 0], v, w, CAM.scaled(6, 5))
    with pytest.raises(ValueError, match="intrinsics tensor"):
        flow_from_disparity(disparity, v, w, torch.ones(1, 4))


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 0.3, 2.0, math.pi - 1e-6])
def test_so3_exp_log_roundtrip(angle):
    axis = np.array([0.3, -0.8, 0.5])
    w = axis / np.linalg.norm(axis) * angle
    R = so3_exp(w)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12, rtol=0)
    assert float(np.linalg.det(R)) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(so3_log(R), w, atol=1e-6 if angle > 3 else 1e-12, rtol=0)


def test_so3_exp_matches_the_hat_map_to_first_order_and_is_batched():
    rng = np.random.default_rng(0)
    w = rng.standard_normal((4, 3)) * 1e-4
    R = so3_exp(w)
    assert R.shape == (4, 3, 3)
    x = rng.standard_normal(3)
    np.testing.assert_allclose(R @ x, x + np.cross(w, x), atol=1e-7, rtol=0)
