"""Losses: warping, appearance, consistency, smoothness, the base loss on real images, and the
refinement losses' gradient path through the RANSAC refit."""
from __future__ import annotations

import pytest
import torch

from egomotion.losses.photometric import appearance, charbonnier
from egomotion.losses.regularizers import consistency, edge_aware_smoothness
from egomotion.losses.unsupervised import LossConfig, StereoPairs, base_loss
from egomotion.losses.warping import disparity_displacement, in_image_mask, sample_at
from egomotion.models.networks import NetworkConfig, Networks
from egomotion.train.dataset import StereoPairDataset, build_pairs
from egomotion.train.sources import find_sources

SIZE = (224, 64)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def real_batch(sample_root):
    """Two real KITTI 06 samples of the bundled sample (two stereo pairs each) at 224x64, grey."""
    sources = find_sources([sample_root])
    pairs = build_pairs(sources, both_directions=False)[10:12]
    dataset = StereoPairDataset(sources, pairs, SIZE, channels=1)
    items = [dataset[i] for i in range(len(dataset))]
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def test_sample_at_integer_shift_and_mask():
    image = torch.arange(5 * 8, dtype=torch.float32).view(1, 1, 5, 8)
    shift = torch.zeros(1, 2, 5, 8)
    shift[:, 0] = 2.0  # sample two columns to the right
    warped = sample_at(image, shift)
    assert torch.allclose(warped[..., :6], image[..., 2:])
    mask = in_image_mask(shift)
    assert mask[..., :6].eq(1).all() and mask[..., 6:].eq(0).all()
    assert not mask.requires_grad


def test_disparity_displacement_signs():
    d = torch.full((1, 1, 2, 3), 1.5)
    assert torch.equal(disparity_displacement(d, "left")[:, 0], -d[:, 0])
    assert torch.equal(disparity_displacement(d, "right")[:, 0], d[:, 0])
    assert disparity_displacement(d, "left")[:, 1].abs().sum() == 0
    with pytest.raises(ValueError):
        disparity_displacement(d, "up")


def test_charbonnier_and_appearance_of_identical_images():
    assert torch.allclose(charbonnier(torch.tensor([0.0, 3.0]), eps=1e-3), torch.tensor([1e-3, 3.0]), atol=1e-6)
    image = torch.rand(2, 3, 16, 20)
    same = appearance(image, image, alpha=0.15)
    other = appearance(image, torch.rand(2, 3, 16, 20), alpha=0.15)
    assert same.shape == (2, 1, 16, 20)
    assert float(same.max()) < 1e-3 < float(other.mean())


def test_consistency_is_zero_for_inverse_warps_and_not_otherwise():
    forward = torch.zeros(1, 2, 12, 16)
    forward[:, 0], forward[:, 1] = 1.5, -0.5
    assert float(consistency(forward, -forward, eps=1e-6).max()) < 1e-5
    assert float(consistency(forward, forward, eps=1e-6).mean()) > 3.0  # |2 * (1.5, -0.5)| = 3.16


def test_smoothness_zero_for_constant_and_edge_aware():
    image = torch.zeros(1, 1, 8, 8)
    image[..., 4:] = 1.0  # a vertical edge between columns 3 and 4
    constant = torch.full((1, 2, 8, 8), 2.0)
    assert float(edge_aware_smoothness(constant, image, eps=1e-6)) < 1e-5
    step_at_edge = torch.zeros(1, 2, 8, 8)
    step_at_edge[..., 4:] = 1.0
    step_elsewhere = torch.zeros(1, 2, 8, 8)
    step_elsewhere[..., 2:] = 1.0
    # The same jump costs less where the image has an edge.
    assert float(edge_aware_smoothness(step_at_edge, image)) < float(edge_aware_smoothness(step_elsewhere, image))


def test_base_loss_prefers_the_true_warps_on_real_images(real_batch):
    """Right image = left shifted by a known disparity, t1 = t0 shifted by a known flow: the true warps must
    score lower than zero warps, for both the flow and the disparity terms."""
    left = real_batch["left0"][:1]
    d, du = 3.0, 2.0
    shift = torch.zeros(1, 2, *left.shape[-2:])
    shift[:, 0] = d
    right = sample_at(left, shift)  # right[x] = left[x + d]  <=> left[x] = right[x - d]: disparity d
    shift[:, 0] = -du
    nxt = sample_at(left, shift)  # nxt[x] = left[x - du]  <=> left[x] matches nxt[x + du]: flow (du, 0)
    nxt_right = sample_at(right, shift)
    pairs = StereoPairs(left, right, nxt, nxt_right)

    def outputs(flow_u: float, disp: float):
        flow = torch.zeros(4, 2, *left.shape[-2:])
        flow[:2, 0] = torch.tensor([flow_u, -flow_u]).view(2, 1, 1)
        flow[2:, 0] = torch.tensor([flow_u, -flow_u]).view(2, 1, 1)
        disparity = torch.full((2, 2, *left.shape[-2:]), disp)
        return [flow], [disparity]

    config = LossConfig(scale_weights=(1.0,))
    _, true_terms, _ = base_loss(pairs, *outputs(du, d), config)
    _, zero_terms, _ = base_loss(pairs, *outputs(0.0, 0.01), config)
    assert true_terms["photometric_flow"] < 0.5 * zero_terms["photometric_flow"]
    assert true_terms["photometric_disparity"] < 0.5 * zero_terms["photometric_disparity"]


def _refinement_grads(real_batch, detach: bool) -> tuple[dict, dict]:
    from egomotion.geometry import RansacConfig
    from egomotion.losses.refinement import refinement_loss

    torch.manual_seed(0)
    nets = Networks.build(NetworkConfig(image_channels=1, input_size=SIZE))
    # Wider heads than the near-zero initialisation, so flow and disparity vary over the image.
    for net in (nets.flow.net, nets.disparity.net):
        for head in (net.predict2, net.predict3, net.predict4):
            torch.nn.init.normal_(head.weight, std=0.02)
    pairs = StereoPairs(real_batch["left0"], real_batch["right0"], real_batch["left1"], real_batch["right1"])
    batch = pairs.left0.shape[0]
    grads: dict[str, dict[str, torch.Tensor | None]] = {}
    for term in ("flow_loss", "disparity_loss"):
        flows = nets.flow(pairs.flow_inputs())
        disps = nets.disparity(pairs.disparity_inputs())
        out = refinement_loss(pairs.left0, pairs.right0, pairs.left1, flows[0][:batch], disps[0][:batch, :1],
                              real_batch["intrinsics"], RansacConfig(threshold_px=1.0, seed=0), LossConfig(),
                              detach_refit=detach)
        assert bool(out.ok.all()) and out.inlier_mask.any()
        loss = getattr(out, term)
        params = {"flow": list(nets.flow.parameters()), "disparity": list(nets.disparity.parameters())}
        grads[term] = {}
        for name, plist in params.items():
            g = torch.autograd.grad(loss, plist, retain_graph=True, allow_unused=True)
            grads[term][name] = torch.cat([(x if x is not None else torch.zeros_like(p)).flatten()
                                           for x, p in zip(g, plist)])
    return grads["flow_loss"], grads["disparity_loss"]


def test_refinement_gradients_reach_both_networks_through_the_refit(real_batch):
    """Flow-from-disparity reaches the flow network, and disparity-from-flow the disparity network, only
    through (v, w) of the inlier refit: with the refit detached those gradients vanish."""
    flow_term, disp_term = _refinement_grads(real_batch, detach=False)
    flow_term_det, disp_term_det = _refinement_grads(real_batch, detach=True)
    # Through the refit: non-zero.
    assert float(flow_term["flow"].abs().sum()) > 0
    assert float(disp_term["disparity"].abs().sum()) > 0
    # Without it: exactly zero for those paths.
    assert float(flow_term_det["flow"].abs().sum()) == 0
    assert float(disp_term_det["disparity"].abs().sum()) == 0
    # The direct paths exist either way and are changed by the refit path.
    assert float(flow_term_det["disparity"].abs().sum()) > 0 and float(disp_term_det["flow"].abs().sum()) > 0
    assert not torch.allclose(flow_term["disparity"], flow_term_det["disparity"])
    assert not torch.allclose(disp_term["flow"], disp_term_det["flow"])


def test_refinement_without_a_ransac_estimate_contributes_nothing(real_batch):
    """Zero disparity everywhere: no valid pixel, RANSAC fails, the losses are 0 (finite), not NaN."""
    from egomotion.geometry import RansacConfig
    from egomotion.losses.refinement import refinement_loss

    b = real_batch
    flow = torch.zeros(2, 2, *SIZE[::-1], requires_grad=True)
    disp = torch.zeros(2, 1, *SIZE[::-1], requires_grad=True)
    out = refinement_loss(b["left0"], b["right0"], b["left1"], flow, disp, b["intrinsics"], RansacConfig(), LossConfig())
    assert not bool(out.ok.any()) and not out.inlier_mask.any()
    total = out.flow_loss + out.disparity_loss
    assert float(total.detach()) == 0.0
    total.backward()
    assert torch.isfinite(flow.grad).all() and torch.isfinite(disp.grad).all()
