"""ONNX export and onnxruntime against eager torch.

Tolerance: |onnx - torch| <= 1e-3 px + 1e-4 * |torch| for flow and disparity (pixels). Both run float32
on the CPU; onnxruntime fuses and reorders the convolutions, so the results differ by rounding (about
1e-6 px seen here), far below what the geometry can resolve (RANSAC threshold 1 px).
"""
from __future__ import annotations

import copy
import json

import numpy as np
import onnx
import pytest
import torch

from egomotion.cli import main
from egomotion.images import read_image
from egomotion.models import NetworkConfig, Networks, save_checkpoint
from egomotion.models.onnx_export import export_onnx
from egomotion.models.onnx_runner import OnnxNetworks

ATOL_PX, RTOL = 1e-3, 1e-4


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def networks():
    torch.manual_seed(3)
    nets = Networks.build(NetworkConfig(image_channels=3))
    for net in (nets.flow.net, nets.disparity.net):
        for head in (net.predict2, net.predict3, net.predict4):
            torch.nn.init.normal_(head.weight, std=0.02)  # outputs of several pixels, not ~0
    return nets.eval()


def _frames(sample_root):
    import cv2

    seq = sample_root / "sequences" / "06" / "image_0"
    out = []
    for name in ("000010.png", "000011.png"):
        grey = cv2.resize(read_image(seq / name), (448, 128), interpolation=cv2.INTER_AREA)
        out.append(np.repeat(grey[None], 3, axis=0)[None].astype(np.float32) / 255.0)
    return out


def test_onnx_matches_torch_on_real_frames(networks, sample_root):
    image0, image1 = _frames(sample_root)
    runner = OnnxNetworks(export_onnx(networks, "test"), threads=1)
    with torch.no_grad():
        t_flow = networks.flow(torch.from_numpy(np.concatenate((image0, image1), axis=1)))[0].numpy()
        t_disp = networks.disparity(torch.from_numpy(image0))[0].numpy()
    o_flow, o_disp = runner.flow(image0, image1), runner.disparity(image0)
    assert o_flow.shape == (1, 2, 128, 448) and o_disp.shape == (1, 2, 128, 448)
    assert np.abs(t_flow).max() > 1.0 and t_disp.min() > 0  # a meaningful range is compared
    np.testing.assert_allclose(o_flow, t_flow, atol=ATOL_PX, rtol=RTOL)
    np.testing.assert_allclose(o_disp, t_disp, atol=ATOL_PX, rtol=RTOL)
    # Dynamic batch axis.
    both = np.concatenate((image0, image1))
    np.testing.assert_allclose(runner.disparity(both)[1:], runner.disparity(image1), atol=ATOL_PX, rtol=RTOL)


def test_export_onnx_command_writes_models_with_metadata(networks, tmp_path, capsys):
    ckpt = tmp_path / "m.ckpt"
    model_id = save_checkpoint(ckpt, networks)
    assert main(["export-onnx", "--checkpoint", str(ckpt), "--out", str(tmp_path / "onnx")]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["model_id"] == model_id
    for name, inputs in (("flow", ["image0", "image1"]), ("disparity", ["image"])):
        model = onnx.load(printed[name])
        onnx.checker.check_model(model)
        assert [i.name for i in model.graph.input] == inputs
        meta = {p.key: p.value for p in model.metadata_props}
        assert meta["model_id"] == model_id and json.loads(meta["network"])["image_channels"] == 3


def test_padded_heads_compute_the_same_outputs(networks):
    """The export's zero-padded heads change no output (float64: exact up to summation order)."""
    from egomotion.models.networks import SlicedHeads

    for name, original in (("flow", networks.flow.net), ("disparity", networks.disparity.net)):
        net = copy.deepcopy(original).double()
        padded = net.padded_heads()
        assert padded is not net and padded.predict4.out_channels == 16, name
        assert net.predict4.out_channels == 2  # the original is left as it was
        x = torch.rand(2, net.conv1[0].in_channels, 64, 96, dtype=torch.float64)
        with torch.no_grad():
            ours, reference = SlicedHeads(padded, 2)(x), net(x)
        for a, b in zip(ours, reference):
            assert a.shape == b.shape
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_exported_convolutions_have_block_sized_inputs(networks):
    """Every exported convolution but the first reads a multiple of 16 channels (onnxruntime's NCHWc kernels)."""
    for name, blob in export_onnx(networks).items():
        graph = onnx.load_from_string(blob).graph
        weights = {init.name: init.dims for init in graph.initializer}
        convs = [node for node in graph.node if node.op_type == "Conv"]
        inputs = [weights[node.input[1]][1] for node in convs]  # weight dims: (out, in, kh, kw)
        assert len(convs) == 11, name
        assert inputs[0] in (3, 6) and all(c % 16 == 0 for c in inputs[1:]), (name, inputs)
        kernels = sorted(weights[node.input[1]][2:] for node in convs)
        assert kernels.count([2, 2]) == 2, (name, kernels)  # the two up-convolutions at the low resolution
