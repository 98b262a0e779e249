"""The learned front end: FlowNet-mini flow and disparity networks from a training checkpoint.

``LearnedFrontend(checkpoint, runtime="onnx")`` exports both networks to ONNX in memory at load time
(about a second) and runs them with onnxruntime on the CPU; ``runtime="torch"`` runs them eagerly
(optionally on CUDA, optionally channels-last). Both give the same numbers to float32 rounding
(tests/models/test_onnx.py states the tolerance).

Images arrive at the processing size (the estimator resizes them); if that differs from the size the
networks were trained at, they are resized to it and the flow and disparity are scaled back, so the
output is always in pixels of the processing size, as the front-end interface requires.

With a motion prior (a guess of the pair's motion: a sequence passes the previous pair's) the flow network runs on
``left_t1`` pre-warped by the flow that guess and the predicted disparity give the static scene, and measures the
residual, as the classical front end's DIS does: unguided, the network's flow falls short of large motions (a pair
2-3 m apart), guided it only has to measure what the guess got wrong (docs/learned.md, "Guided flow").
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence, Union

import cv2
import numpy as np
import torch

from ..camera import REFERENCE_WIDTH, Camera
from ..concurrency import available_cores
from ..geometry.arrays import pixel_coordinates
from ..geometry.rigid_flow import rigid_flow
from ..images import ImageError, to_gray
from .base import FrontendOutput
from .classical import ClassicalConfig, inside_border
from .classical.sparse_guide import sparse_motion
from .classical.stereo import PreparedDisparity

RUNTIMES = ("onnx", "torch")
# One pair of :meth:`LearnedFrontend.predict_batch`: (left_t, right_t, left_t1, camera, prepared or None), optionally
# followed by the pair's motion prior (a 4x4 guess of T(t->t+1), or None).
BatchPair = Union[tuple[np.ndarray, Union[np.ndarray, None], np.ndarray, Camera, Union["PreparedLeft", None]],
                  tuple[np.ndarray, Union[np.ndarray, None], np.ndarray, Camera, Union["PreparedLeft", None],
                        Union[np.ndarray, None]]]
# The sparse guide of a chain's restart, as the classical front end's defaults make it (corners, yaw search,
# photometric search and check): it needs a disparity and two images, which the networks provide as well as SGBM.
_SPARSE_GUIDE = ClassicalConfig()


class LearnedFrontend:
    """Dense flow (left t -> t+1) and left disparity at t from the trained networks."""

    name = "learned"

    def __init__(self, checkpoint: str | Path, runtime: str = "onnx", threads: int | None = None,
                 device: str = "cpu", channels_last: bool = False, border: float | None = None,
                 motion_prior: bool = True) -> None:
        """``border``: px at KITTI's native width (scaled with the image) where the predictions are not used; None
        takes the classical front end's (``ClassicalConfig.border``): the networks' outputs there come from zero
        padding, and the pseudo-labels they were trained on have none there either. ``motion_prior``: whether
        :meth:`predict` takes one (the Estimator then passes it, and guides a chain's restart by
        :meth:`sparse_motion`); False: every pair unguided."""
        from ..models.checkpoint import load_checkpoint

        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
        ckpt = load_checkpoint(checkpoint, map_location="cpu", with_optimizer=False)
        self.border = ClassicalConfig.border if border is None else float(border)
        self.checkpoint = Path(checkpoint)
        self.model_id = ckpt.model_id
        self.config = ckpt.networks.config
        # the paper's disparity network sees the left image only (Monodepth-style); a stereo one both
        self.uses_right_image = self.config.disparity_input == "stereo"
        self.uses_motion_prior = bool(motion_prior)
        self.runtime = runtime
        # onnxruntime on the CPU may go on in a forked process, with new sessions from after_fork(); torch
        # (CUDA contexts, OpenMP pools) may not (egomotion.odometry.processes)
        self.fork_safe = runtime == "onnx"
        self._onnx = None
        self._networks = None
        if runtime == "onnx":
            from ..models.onnx_export import export_onnx
            from ..models.onnx_runner import OnnxNetworks

            self._onnx = OnnxNetworks(export_onnx(ckpt.networks, self.model_id), threads)
        else:
            if threads:
                torch.set_num_threads(threads)
            self.device = torch.device(device)
            self._memory_format = torch.channels_last if channels_last else torch.contiguous_format
            self._networks = ckpt.networks.eval().to(self.device)
            for module in self._networks.modules().values():
                module.to(memory_format=self._memory_format)

    def after_fork(self, processes: int) -> None:
        """In a forked process, one of ``processes`` that share the cores (``egomotion.odometry.processes``): new
        onnxruntime sessions with the cores divided between the processes."""
        if self._onnx is not None:
            self._onnx.reopen(max(1, available_cores() // processes))

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) the networks run at."""
        return tuple(self.config.input_size)  # type: ignore[return-value]

    def _tensor(self, image: np.ndarray, name: str) -> np.ndarray:
        """uint8 HxW / HxWx3 -> float32 (1, C, h, w) in [0, 1] at the network size."""
        if image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise ImageError(f"{name}: expected uint8 HxW or HxWx3, got {image.dtype} {image.shape}")
        if self.config.image_channels == 1:
            image = to_gray(image)
        elif image.ndim == 2:
            image = np.repeat(image[:, :, None], 3, axis=2)
        width, height = self.input_size
        if (image.shape[1], image.shape[0]) != (width, height):
            image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA
                               if image.shape[1] > width else cv2.INTER_LINEAR)
        if image.ndim == 2:
            image = image[:, :, None]
        return (image.transpose(2, 0, 1)[None].astype(np.float32) / 255.0)

    def _disparity_input(self, left: np.ndarray, right_t: np.ndarray | None) -> np.ndarray:
        """The disparity network's input from the left tensor and, for a stereo network, the right image."""
        if not self.uses_right_image:
            return left
        if right_t is None:
            raise ImageError("right_t: this model's disparity network needs the right image (disparity_input stereo)")
        return np.concatenate((left, self._tensor(right_t, "right_t")), axis=1)

    def _disparity(self, left: np.ndarray) -> np.ndarray:
        """The disparity network on a (1, C, h, w) input (2C for a stereo network): (1, 2, h, w), network pixels."""
        if self._onnx is not None:
            return self._onnx.disparity(left)
        with torch.inference_mode():
            return self._networks.disparity(self._to_torch(left))[0].float().cpu().numpy()

    def _flow(self, image0: np.ndarray, image1: np.ndarray) -> np.ndarray:
        """The flow network on two (1, C, h, w) inputs: (1, 2, h, w), network pixels."""
        if self._onnx is not None:
            return self._onnx.flow(image0, image1)
        with torch.inference_mode():
            pair = torch.cat((self._to_torch(image0), self._to_torch(image1)), dim=1)
            return self._networks.flow(pair)[0].float().cpu().numpy()

    def _to_torch(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(a).to(self.device).contiguous(memory_format=self._memory_format)

    def prepare(self, left_t: np.ndarray, right_t: np.ndarray | None, camera: Camera) -> PreparedLeft:
        """The disparity network on a left image ahead of time, for ``predict(..., prepared=...)`` once the
        next left image exists (``Estimator.prepare`` calls it between frames of a stream)."""
        started = time.perf_counter()
        _check_camera(camera, left_t.shape[1], left_t.shape[0])
        tensor = self._tensor(left_t, "left_t")
        disparity = self._disparity(self._disparity_input(tensor, right_t))
        return PreparedLeft(left_t, tensor, disparity, (time.perf_counter() - started) * 1e3)

    def predict(self, left_t: np.ndarray, right_t: np.ndarray | None, left_t1: np.ndarray,
                camera: Camera, prepared: PreparedLeft | None = None,
                motion_prior: np.ndarray | None = None) -> FrontendOutput:
        """Flow and left disparity in pixels of the input (processing) size; ``right_t`` is not needed by the
        paper's Monodepth-style disparity network (it may be None then) but, when given, is checked for
        consistency; a stereo disparity network (``uses_right_image``) needs it.
        ``prepared``: :meth:`prepare` of this very ``left_t`` array (else ignored), whose disparity is used.
        ``motion_prior``: a guess of ``T(t->t+1)`` (4x4): the flow network then measures the residual on
        ``left_t1`` pre-warped by the flow the guess gives the predicted disparity (:meth:`prior_flow`), and the
        flow returned is that residual composed with the guess's flow."""
        return self.predict_batch([(left_t, right_t, left_t1, camera, prepared, motion_prior)])[0]

    def sparse_motion(self, prepared: PreparedLeft, left_t1: np.ndarray, camera: Camera,
                      fallback: np.ndarray | None = None, corners_only: bool = False) -> np.ndarray | None:
        """``T(t->t+1)`` from sparse corners of the prepared frame tracked into ``left_t1`` at the network's
        disparity, else from the searches the classical front end makes (its
        :meth:`egomotion.frontends.classical.ClassicalFrontend.sparse_motion`, with its default settings), or None:
        the guide of a pair that has no previous motion. ``left_t1`` and ``camera`` at the processing size."""
        height, width = prepared.left.shape[:2]
        _check_camera(camera, width, height)
        disparity = self._at_processing_size(prepared.disparity[0, 0], width, height)
        valid = _disparity_valid(disparity) & inside_border(height, width, self._border_px(width))
        frame = PreparedDisparity(prepared.left, None, to_gray(prepared.left), disparity, valid, prepared.prepare_ms)
        return sparse_motion(frame, to_gray(left_t1), camera, _SPARSE_GUIDE.sparse_yaw_search,
                             _SPARSE_GUIDE.sparse_photometric_search, fallback, corners_only,
                             _SPARSE_GUIDE.sparse_photometric_check)

    def prior_flow(self, disparity: np.ndarray, camera: Camera, pose: np.ndarray) -> np.ndarray:
        """The flow (HxWx2, network pixels) that ``pose`` gives the static scene at the network's ``disparity``
        (HxW at the network size; at or below 0: infinitely far), ``camera`` at the processing size."""
        net_w, net_h = self.input_size
        return rigid_flow(np.maximum(disparity, 0.0), camera.scaled(net_w, net_h), pose)

    def predict_batch(self, pairs: Sequence[BatchPair]) -> list[FrontendOutput]:
        """:meth:`predict` of several pairs (of one sequence or of many) with one network forward each: one flow
        run on the stacked pairs, one disparity run on those without a prepared disparity. Each output is that
        pair's :meth:`predict` to float32 rounding (a batched convolution may sum in another order); the
        timings are the batch's, with ``batch_pairs`` its size."""
        inputs = [self._inputs(*pair) for pair in pairs]
        if not inputs:
            return []
        t0 = time.perf_counter()
        todo = [i for i, item in enumerate(inputs) if item.disparity is None]
        if todo:
            stacked = np.concatenate([inputs[i].disparity_input for i in todo], axis=0)
            for i, disparity in zip(todo, self._disparity(stacked)):
                inputs[i].disparity = disparity[None]
        disparity_ms = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        priors = [None if item.motion_prior is None
                  else self.prior_flow(item.disparity[0, 0], item.camera, item.motion_prior) for item in inputs]
        targets = [item.following if prior is None else _warped(item.following, prior)
                   for item, prior in zip(inputs, priors)]
        prior_ms = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        flows = self._flow(np.concatenate([item.left for item in inputs], axis=0), np.concatenate(targets, axis=0))
        flow_ms = (time.perf_counter() - t0) * 1e3
        outputs = []
        for item, flow, prior in zip(inputs, flows, priors):
            timings = {"network_preprocess": item.preprocess_ms, "flow": flow_ms}
            if item.disparity_input is not None:  # its disparity was this batch's work, not prepared ahead
                timings["disparity"] = disparity_ms
            if prior is not None:
                flow = _composed(flow, prior)
                timings["flow_prior"] = prior_ms
            if len(inputs) > 1:
                timings["batch_pairs"] = float(len(inputs))
            outputs.append(self._output(flow[None], item.disparity, item.width, item.height, timings))
        return outputs

    def _inputs(self, left_t: np.ndarray, right_t: np.ndarray | None, left_t1: np.ndarray, camera: Camera,
                prepared: PreparedLeft | None, motion_prior: np.ndarray | None = None) -> _NetworkInputs:
        """One pair checked and made network inputs (its prepared disparity, if any, taken over; its motion prior
        dropped unless :attr:`uses_motion_prior`)."""
        height, width = left_t.shape[:2]
        for name, image in (("right_t", right_t), ("left_t1", left_t1)):
            if image is not None and image.shape[:2] != (height, width):
                raise ImageError(f"{name}: size {image.shape[1]}x{image.shape[0]} differs from left_t's {width}x{height}")
        _check_camera(camera, width, height)
        if prepared is not None and prepared.left is not left_t:
            prepared = None
        t0 = time.perf_counter()
        left = prepared.tensor if prepared is not None else self._tensor(left_t, "left_t")
        following = self._tensor(left_t1, "left_t1")
        disparity_input = None if prepared is not None else self._disparity_input(left, right_t)
        if motion_prior is not None:
            motion_prior = np.asarray(motion_prior, dtype=np.float64)
            if motion_prior.shape != (4, 4) or not np.isfinite(motion_prior).all():
                raise ValueError(f"motion_prior must be a finite 4x4 pose, got shape {motion_prior.shape}")
        return _NetworkInputs(width, height, left, following, disparity_input,
                              None if prepared is None else prepared.disparity, (time.perf_counter() - t0) * 1e3,
                              camera, motion_prior if self.uses_motion_prior else None)

    def _output(self, flow: np.ndarray, disparity: np.ndarray, width: int, height: int,
                timings: dict[str, float]) -> FrontendOutput:
        """The networks' (1, 2, h, w) flow and disparity as a front-end output at the processing size."""
        flow = flow[0].transpose(1, 2, 0)  # (h, w, 2)
        net_w, net_h = self.input_size
        if (net_w, net_h) != (width, height):
            flow = cv2.resize(flow, (width, height), interpolation=cv2.INTER_LINEAR)
            flow = flow * np.array([width / net_w, height / net_h], dtype=np.float32)
        flow = np.ascontiguousarray(flow, dtype=np.float32)
        disp = self._at_processing_size(disparity[0, 0], width, height)
        xs = np.arange(width, dtype=np.float32)[None, :]
        ys = np.arange(height, dtype=np.float32)[:, None]
        tx, ty = xs + flow[..., 0], ys + flow[..., 1]
        flow_valid = (tx >= 0) & (tx <= width - 1) & (ty >= 0) & (ty <= height - 1)
        flow_valid &= inside_border(height, width, self._border_px(width))
        disparity_valid = _disparity_valid(disp)
        return FrontendOutput(flow=flow, disparity=disp, flow_valid=flow_valid, disparity_valid=disparity_valid,
                              timings_ms=timings)

    def _at_processing_size(self, disparity: np.ndarray, width: int, height: int) -> np.ndarray:
        """The network's left disparity (HxW, network pixels) at the processing size, in its pixels."""
        net_w, net_h = self.input_size
        if (net_w, net_h) != (width, height):
            disparity = cv2.resize(disparity, (width, height), interpolation=cv2.INTER_LINEAR) * (width / net_w)
        return np.ascontiguousarray(disparity, dtype=np.float32)

    def _border_px(self, width: int) -> int:
        """The unused border in px at ``width``."""
        return int(round(self.border * width / REFERENCE_WIDTH))


def _disparity_valid(disparity: np.ndarray) -> np.ndarray:
    """Positive disparities whose matching right pixel is inside the image."""
    xs = np.arange(disparity.shape[1], dtype=np.float32)[None, :]
    return (disparity > 0) & (xs - disparity >= 0)


def _warped(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """A (1, C, h, w) network input sampled at ``x + flow(x)`` (bilinear, the border replicated, as DIS's guided
    input): the t+1 image as the guess says the t image sees it."""
    grid_x, grid_y = pixel_coordinates(*flow.shape[:2])
    planes = np.ascontiguousarray(image[0].transpose(1, 2, 0))
    warped = cv2.remap(planes, grid_x + flow[..., 0], grid_y + flow[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    return warped.reshape(planes.shape).transpose(2, 0, 1)[None].astype(np.float32, copy=False)


def _composed(residual: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """The flow (2, h, w) of a pixel x that the network moved by ``residual`` (2, h, w) in the warped image, i.e.
    to ``x + r`` there, which is the t+1 image at ``x + r + prior(x + r)``."""
    grid_x, grid_y = pixel_coordinates(*prior.shape[:2])
    landed = cv2.remap(prior, grid_x + residual[0], grid_y + residual[1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    return residual + landed.transpose(2, 0, 1)


@dataclass
class _NetworkInputs:
    """One pair's network inputs in a batch (``disparity``: prepared ahead, or filled in by the batch)."""

    width: int
    height: int
    left: np.ndarray  # (1, C, h, w)
    following: np.ndarray  # (1, C, h, w)
    disparity_input: np.ndarray | None  # (1, C or 2C, h, w) when the batch must run the disparity network
    disparity: np.ndarray | None  # (1, 2, h, w)
    preprocess_ms: float
    camera: Camera  # at the processing size
    motion_prior: np.ndarray | None  # the 4x4 guess of T(t->t+1) the flow is guided by, or None


@dataclass(frozen=True, eq=False)
class PreparedLeft:
    """``LearnedFrontend.prepare``'s result: a left image's network input and disparity, computed ahead."""

    left: np.ndarray  # the array it was computed from (predict uses it for this very array only)
    tensor: np.ndarray
    disparity: np.ndarray
    prepare_ms: float


def _check_camera(camera: Camera, width: int, height: int) -> None:
    """``ImageError`` unless the camera has the images' size (prepare and predict share the rule)."""
    if camera.size != (width, height):
        raise ImageError(f"camera is {camera.width}x{camera.height} but the images are {width}x{height}")
