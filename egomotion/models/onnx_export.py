"""Export the two networks to ONNX (inference heads only: the full-resolution outputs).

Graphs: ``flow``: inputs ``image0``, ``image1`` (N, C, H, W) float in [0, 1] -> ``flow`` (N, 2, H, W)
pixels; ``disparity``: input ``image`` (the left image, or left and right stacked on the channels for a
``disparity_input="stereo"`` network) -> ``disparity`` (N, 2, H, W) pixels (left, right). The batch axis
is dynamic; H x W is the network's ``input_size``. Each model carries ``model_id`` and the network
config in its metadata. The TorchScript-based exporter is used (``dynamo=False``): it needs no
``onnxscript`` and handles these plain convolutional graphs exactly. The exported decoder has zero-padded
prediction heads (:meth:`~egomotion.models.networks.FlowNetMini.padded_heads`): the same outputs, faster in
onnxruntime. (Its up-convolutions run at the low resolution in torch as well: ``networks._Upconv``.)
"""
from __future__ import annotations

import copy
import io
import json
import warnings
from pathlib import Path

import torch
from torch import nn

from .networks import DisparityNetwork, FlowNetwork, Networks, SlicedHeads

OPSET = 17


class FlowInference(nn.Module):
    """``(image0, image1) -> flow`` at full resolution."""

    def __init__(self, net: FlowNetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, image0: torch.Tensor, image1: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat((image0, image1), dim=1))[0]


class DisparityInference(nn.Module):
    """``image -> (left, right) disparity`` at full resolution."""

    def __init__(self, net: DisparityNetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.net(image)[0]


def _for_onnxruntime(network: FlowNetwork | DisparityNetwork) -> FlowNetwork | DisparityNetwork:
    """A copy of ``network`` computing the same outputs faster in onnxruntime: SIMD-block-sized decoder channels
    (:meth:`FlowNetMini.padded_heads`: its fastest convolution kernels need them) and the up-convolutions' kernels
    as constants (``_Upconv.frozen``)."""
    fast = copy.deepcopy(network)  # the caller's network stays as it is
    net = fast.net.padded_heads()
    net.upconv3, net.upconv2 = net.upconv3.frozen(), net.upconv2.frozen()
    fast.net = SlicedHeads(net, network.net.predict4.out_channels)
    return fast


def _export(module: nn.Module, args: tuple[torch.Tensor, ...], inputs: list[str], output: str,
            metadata: dict[str, str]) -> bytes:
    import onnx

    buffer = io.BytesIO()
    axes = {name: {0: "batch"} for name in inputs + [output]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation notice
        torch.onnx.export(module, args, buffer, input_names=inputs, output_names=[output],
                          dynamic_axes=axes, opset_version=OPSET, dynamo=False, do_constant_folding=True)
    model = onnx.load_from_string(buffer.getvalue())
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    return model.SerializeToString()


def export_onnx(networks: Networks, model_id: str = "") -> dict[str, bytes]:
    """Serialized ONNX models ``{"flow": bytes, "disparity": bytes}`` of ``networks`` (CPU, eval mode)."""
    config = networks.config
    width, height = config.input_size
    c = config.image_channels
    meta = {"model_id": model_id, "network": json.dumps(config.to_dict())}
    flow = FlowInference(_for_onnxruntime(networks.flow)).to("cpu").eval()
    disp = DisparityInference(_for_onnxruntime(networks.disparity)).to("cpu").eval()
    image = torch.rand(1, c, height, width)
    with torch.no_grad():
        return {
            "flow": _export(flow, (image, image.flip(-1)), ["image0", "image1"], "flow", meta),
            "disparity": _export(disp, (torch.rand(1, networks.disparity.in_channels, height, width),), ["image"],
                                 "disparity", meta),
        }


def write_onnx(networks: Networks, out_dir: str | Path, model_id: str = "") -> dict[str, Path]:
    """Write ``flow.onnx`` and ``disparity.onnx`` into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, blob in export_onnx(networks, model_id).items():
        paths[name] = out / f"{name}.onnx"
        paths[name].write_bytes(blob)
    return paths
