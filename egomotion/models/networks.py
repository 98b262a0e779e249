"""FlowNet-mini: the paper's two small fully convolutional networks (Network Architecture).

Both networks are FlowNet-S (Dosovitskiy et al. 2015) cut down as the paper describes:

* the encoder keeps FlowNet-S's first six convolutions (conv1, conv2, conv3, conv3_1, conv4, conv4_1)
  and drops the final three (conv5, conv5_1, conv6), with every channel count halved, so a 128x448 input
  reaches a 256 x 8 x 28 bottleneck (stride 16);
* the decoder drops FlowNet-S's first two up-convolutions (deconv5, deconv4) and keeps the last two
  (halved: 64 and 32 channels), each followed by a skip connection from the encoder and a 3x3 prediction
  head, giving predictions at strides 16, 8 and 4; the stride-4 one is bilinearly upsampled to the input
  size (as FlowNet does).

Up-convolutions are "nearest x2 + 3x3 conv" rather than FlowNet's 4x4 transposed convolutions: no
checkerboard artefacts and a parameter count (3.0 M for both networks at 3 input channels) close to the
paper's 2,943,496 (4x4 transposed convolutions give 3.3 M).

Units: every scale of both networks is in pixels of the full input resolution, so a prediction at
stride ``s`` must be divided by ``s`` to be used on that scale's grid. Disparities are positive:
``sigmoid * max_disparity * width`` (Monodepth's bounded disparity). The disparity network sees the left
image only and predicts the left disparity (channel 0, ``left[y,x] <-> right[y,x-d]``) and the right
disparity (channel 1, ``right[y,x] <-> left[y,x+d]``), as Monodepth does.
"""
from __future__ import annotations

from copy import deepcopy
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from ..config_dict import DictConfig

STRIDE = 16  # input sizes must be multiples of the bottleneck stride
PAPER_PARAMS = 2_943_496  # both networks together, paper Table "Comparison of model size"
DISPARITY_INPUTS = ("left", "stereo")


@dataclass
class NetworkConfig(DictConfig):
    """Architecture settings recorded in every checkpoint.

    ``image_channels``: 3 (RGB; grey images are replicated) or 1 (grey; RGB is converted).
    ``width``: channels of conv1 (FlowNet-S has 64; halved to 32); the rest scale with it.
    ``max_disparity``: the largest disparity as a fraction of the image width (0.2 = 90 px at 448,
    depth >= 1.6 m on KITTI at that size). ``disparity_init``: initial disparity as a fraction of the
    width (the head's bias starts there, about 5 px at 448, KITTI's median).
    ``flow_gain``: pixels per unit of the flow head (FlowNet scales its targets by 1/20).
    ``input_size``: (width, height) the networks were built/trained for.
    ``disparity_input``: ``"left"``, the paper's monocular disparity network (Monodepth-style, the left image
    only), or ``"stereo"``, the left and right images stacked on the channels (DispNet-style: a matching problem,
    which a small network trained on a few hundred frames learns far better than depth from one image;
    docs/training.md, ablation).
    """

    image_channels: int = 3
    width: int = 32
    max_disparity: float = 0.2
    disparity_init: float = 0.012
    flow_gain: float = 20.0
    input_size: tuple[int, int] = (448, 128)
    leaky_slope: float = 0.1
    disparity_input: str = "left"

    def __post_init__(self) -> None:
        if self.image_channels not in (1, 3):
            raise ValueError(f"image_channels must be 1 or 3, got {self.image_channels}")
        if self.disparity_input not in DISPARITY_INPUTS:
            raise ValueError(f"disparity_input must be one of {', '.join(DISPARITY_INPUTS)}, got {self.disparity_input!r}")
        if not 0 < self.disparity_init < self.max_disparity <= 1:
            raise ValueError("need 0 < disparity_init < max_disparity <= 1")
        self.input_size = tuple(int(v) for v in self.input_size)  # type: ignore[assignment]
        check_size(*self.input_size)


def check_size(width: int, height: int) -> None:
    """Raise ``ValueError`` unless both sides are positive multiples of the network stride (16)."""
    if width <= 0 or height <= 0 or width % STRIDE or height % STRIDE:
        raise ValueError(f"network input size must be multiples of {STRIDE}, got {width}x{height}")


def _conv(cin: int, cout: int, kernel: int, stride: int, slope: float) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, kernel // 2), nn.LeakyReLU(slope, inplace=True))


# For an output row of parity a (0: even, 1: odd), which rows of the 3x3 kernel read each of the two low-resolution
# rows under it (offsets -1, 0 for even rows; 0, +1 for odd rows): nearest x2 repeats every input row twice.
_PHASE_TAPS = {0: ([0], [1, 2]), 1: ([0, 1], [2])}
_PHASES = ((0, 0), (0, 1), (1, 0), (1, 1))  # (row, column) parity, in pixel_shuffle's channel order


def _phase_kernels(weight: torch.Tensor) -> torch.Tensor:
    """(4C, Cin, 2, 2): for each output phase, the 3x3 kernel's taps summed onto the 2x2 input pixels it reads."""
    kernels = []
    for a, b in _PHASES:
        rows = [weight[:, :, taps].sum(dim=2) for taps in _PHASE_TAPS[a]]  # (C, Cin, 3) each
        kernels.append(torch.stack([torch.stack([row[:, :, taps].sum(dim=2) for taps in _PHASE_TAPS[b]], dim=-1)
                                    for row in rows], dim=-2))
    return torch.cat(kernels)


class _Upconv(nn.Module):
    """Nearest-neighbour x2 then 3x3 conv + LeakyReLU (the decoder's up-convolution).

    Computed at the low resolution: nearest x2 repeats each input pixel 2x2, so each of the four output phases
    (row and column parity) of the 3x3 convolution is a 2x2 convolution of the input with summed taps. One 2x2
    convolution with 4x the channels, the phases cut out and interleaved (pixel shuffle), gives the same numbers
    (summation order aside; tests/models/test_models.py) for 2.25x fewer multiply-adds, and no nearest-upsampling pass in
    the backward: forward + backward of the 194 -> 32 layer at batch 16, 2 threads, 171-256 -> 63-78 ms; in
    onnxruntime (one core, 208 -> 32 at 16x56) 3.9 -> 1.7 ms. The parameters stay the 3x3 convolution's.
    """

    def __init__(self, cin: int, cout: int, slope: float) -> None:
        super().__init__()
        self.conv = _conv(cin, cout, 3, 1, slope)

    def frozen(self) -> "_Upconv":
        """A copy whose phase kernels are computed once, for export: the graph then holds them as constants
        (onnxruntime prepacks constant weights for its fastest kernels)."""
        copy = deepcopy(self)
        with torch.no_grad():
            copy.register_buffer("frozen_kernel", _phase_kernels(self.conv[0].weight).clone())
        return copy

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv, activation = self.conv[0], self.conv[1]
        n, _, height, width = x.shape
        c = conv.out_channels
        kernel = getattr(self, "frozen_kernel", None)
        kernel = _phase_kernels(conv.weight) if kernel is None else kernel
        out = activation(F.conv2d(x, kernel, conv.bias.repeat(4), padding=1))
        # (N, 4C, H+1, W+1): phase (a, b) is the H x W window starting at (a, b)
        phases = [out[:, k * c:(k + 1) * c, a:a + height, b:b + width] for k, (a, b) in enumerate(_PHASES)]
        return F.pixel_shuffle(torch.stack(phases, dim=2).reshape(n, 4 * c, height, width), 2)

    def reference(self, x: torch.Tensor) -> torch.Tensor:
        """The definition, for tests: upsample, then the 3x3 convolution."""
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


def _up2(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)


class FlowNetMini(nn.Module):
    """The shared encoder-decoder; ``FlowNetwork`` and ``DisparityNetwork`` choose inputs and outputs.

    ``forward`` returns the raw head outputs finest first: strides 4, 8, 16 (``out_channels`` each).
    """

    def __init__(self, in_channels: int, out_channels: int, width: int = 32, slope: float = 0.1) -> None:
        super().__init__()
        c = width
        self.conv1 = _conv(in_channels, c, 7, 2, slope)  # /2
        self.conv2 = _conv(c, 2 * c, 5, 2, slope)  # /4
        self.conv3 = _conv(2 * c, 4 * c, 5, 2, slope)  # /8
        self.conv3_1 = _conv(4 * c, 4 * c, 3, 1, slope)
        self.conv4 = _conv(4 * c, 8 * c, 3, 2, slope)  # /16
        self.conv4_1 = _conv(8 * c, 8 * c, 3, 1, slope)  # bottleneck: 256 x 8 x 28 at 128x448
        k = out_channels
        self.predict4 = nn.Conv2d(8 * c, k, 3, 1, 1)
        self.upconv3 = _Upconv(8 * c, 2 * c, slope)
        self.predict3 = nn.Conv2d(2 * c + 4 * c + k, k, 3, 1, 1)
        self.upconv2 = _Upconv(2 * c + 4 * c + k, c, slope)
        self.predict2 = nn.Conv2d(c + 2 * c + k, k, 3, 1, 1)
        for head in (self.predict4, self.predict3, self.predict2):
            # Small heads: the networks start near zero flow / the initial disparity, not at noise.
            nn.init.normal_(head.weight, std=1e-3)
            nn.init.zeros_(head.bias)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c2 = self.conv2(self.conv1(x))
        c3 = self.conv3_1(self.conv3(c2))
        c4 = self.conv4_1(self.conv4(c3))
        return c2, c3, c4

    def padded_heads(self, block: int = 16) -> "FlowNetMini":
        """An equivalent copy whose prediction heads have extra all-zero output channels, so that every
        decoder concatenation (up-convolution + skip + upsampled prediction) has a multiple of ``block``
        channels; :class:`SlicedHeads` of it gives this network's outputs exactly (the extra weights are 0).

        Why: onnxruntime's blocked-layout (NCHWc) convolution kernels take only channel counts that are
        multiples of the SIMD block (16 floats with AVX-512). With 2-channel heads the concatenations have
        194 and 98 channels and the decoder's largest convolution falls back to the plain kernel: 19.4 ->
        16.2 ms per network at 448x128 on one core (``python -m benchmarks.learned``, docs/benchmarks.md).
        Returns ``self`` when no head size up to ``out_channels + 4 * block`` pads both concatenations."""
        k = self.predict4.out_channels
        skip3 = self.predict3.in_channels - k  # up-convolution + encoder skip channels at stride 8
        skip2 = self.predict2.in_channels - k  # ... at stride 4
        padded = next((n for n in range(k, k + 4 * block + 1) if (skip3 + n) % block == 0
                       and (skip2 + n) % block == 0), None)
        if padded is None or padded == k:
            return self
        copy = deepcopy(self)
        copy.predict4 = _padded_conv(self.predict4, padded, self.predict4.in_channels)
        copy.predict3 = _padded_conv(self.predict3, padded, skip3 + padded)
        copy.upconv2.conv[0] = _padded_conv(self.upconv2.conv[0], self.upconv2.conv[0].out_channels, skip3 + padded)
        copy.predict2 = _padded_conv(self.predict2, padded, skip2 + padded)
        return copy

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        c2, c3, c4 = self.encode(x)
        p4 = self.predict4(c4)
        d3 = torch.cat((self.upconv3(c4), c3, _up2(p4)), dim=1)
        p3 = self.predict3(d3)
        d2 = torch.cat((self.upconv2(d3), c2, _up2(p3)), dim=1)
        p2 = self.predict2(d2)
        return [p2, p3, p4]


def _padded_conv(conv: nn.Conv2d, out_channels: int, in_channels: int) -> nn.Conv2d:
    """``conv`` with zero weights (and biases) appended for the extra output and input channels."""
    padded = nn.Conv2d(in_channels, out_channels, conv.kernel_size, conv.stride, conv.padding)
    with torch.no_grad():
        padded.weight.zero_()
        padded.bias.zero_()
        padded.weight[: conv.out_channels, : conv.in_channels] = conv.weight
        padded.bias[: conv.out_channels] = conv.bias
    return padded.to(conv.weight.device, conv.weight.dtype)


class SlicedHeads(nn.Module):
    """A :meth:`FlowNetMini.padded_heads` network that returns only the first ``channels`` of each head."""

    def __init__(self, net: FlowNetMini, channels: int) -> None:
        super().__init__()
        self.net, self.channels = net, channels

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return [p[:, : self.channels] for p in self.net(x)]


class FlowNetwork(nn.Module):
    """Optical flow from two frames (``2 * image_channels`` in): ``(du, dv)`` in input pixels.

    ``forward(pair)`` returns ``[full, stride 8, stride 16]``: the stride-4 head upsampled to the input size
    first, then the coarser heads on their own grids (values still in full-resolution pixels).
    """

    def __init__(self, config: NetworkConfig | None = None) -> None:
        super().__init__()
        self.config = config or NetworkConfig()
        self.net = FlowNetMini(2 * self.config.image_channels, 2, self.config.width, self.config.leaky_slope)

    def forward(self, pair: torch.Tensor) -> list[torch.Tensor]:
        height, width = pair.shape[-2:]
        p2, p3, p4 = (p * self.config.flow_gain for p in self.net(pair))
        full = F.interpolate(p2, size=(height, width), mode="bilinear", align_corners=False)
        return [full, p3, p4]


class DisparityNetwork(nn.Module):
    """Left and right disparities from the left image, or from the left and right images stacked on the channels
    (``config.disparity_input``; ``in_channels`` in), positive, in input pixels.

    ``forward(image)`` returns ``[full, stride 8, stride 16]``, each (N, 2, h, w): channel 0 the left
    disparity, channel 1 the right disparity.
    """

    def __init__(self, config: NetworkConfig | None = None) -> None:
        super().__init__()
        self.config = config or NetworkConfig()
        self.in_channels = self.config.image_channels * (2 if self.config.disparity_input == "stereo" else 1)
        self.net = FlowNetMini(self.in_channels, 2, self.config.width, self.config.leaky_slope)
        fraction = self.config.disparity_init / self.config.max_disparity
        bias = float(torch.logit(torch.tensor(fraction)))
        for head in (self.net.predict4, self.net.predict3, self.net.predict2):
            nn.init.constant_(head.bias, bias)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        height, width = image.shape[-2:]
        scale = self.config.max_disparity * width
        p2, p3, p4 = (torch.sigmoid(p) * scale for p in self.net(image))
        full = F.interpolate(p2, size=(height, width), mode="bilinear", align_corners=False)
        return [full, p3, p4]


@dataclass
class Networks:
    """The pair of networks the front end and the trainer use together."""

    flow: FlowNetwork
    disparity: DisparityNetwork
    config: NetworkConfig = field(default_factory=NetworkConfig)

    @classmethod
    def build(cls, config: NetworkConfig | None = None) -> "Networks":
        config = config or NetworkConfig()
        return cls(FlowNetwork(config), DisparityNetwork(config), config)

    def modules(self) -> dict[str, nn.Module]:
        return {"flow": self.flow, "disparity": self.disparity}

    def to(self, device: torch.device | str) -> "Networks":
        self.flow.to(device)
        self.disparity.to(device)
        return self

    def train(self, mode: bool = True) -> "Networks":
        self.flow.train(mode)
        self.disparity.train(mode)
        return self

    def eval(self) -> "Networks":
        return self.train(False)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def bottleneck_shape(config: NetworkConfig | None = None, width: int = 448, height: int = 128) -> list[int]:
    """[C, H, W] of the encoder's last activation for an input of ``width`` x ``height``."""
    config = config or NetworkConfig()
    net = FlowNetMini(config.image_channels, 2, config.width)
    with torch.no_grad():
        _, _, c4 = net.encode(torch.zeros(1, config.image_channels, height, width))
    return list(c4.shape[1:])


def model_info(config: NetworkConfig | None = None) -> dict:
    """Parameter counts and bottleneck at 128x448 (what ``egomotion model-info`` prints)."""
    nets = Networks.build(config)
    flow, disp = count_parameters(nets.flow), count_parameters(nets.disparity)
    return {
        "flow_params": flow,
        "disparity_params": disp,
        "total_params": flow + disp,
        "paper_total_params": PAPER_PARAMS,
        "difference_from_paper": flow + disp - PAPER_PARAMS,
        "bottleneck": bottleneck_shape(nets.config, 448, 128),
        "config": nets.config.to_dict(),
    }
