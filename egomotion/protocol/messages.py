"""Protocol v1 messages: pydantic headers plus the envelope blobs, with encode/decode functions.

A frame message carries one stereo pair; a result message answers one frame (docs/protocol.md).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (BaseModel, ConfigDict, Field, SerializerFunctionWrapHandler, ValidationError, model_serializer,
                      model_validator)

from ..camera import CalibrationError, Camera
from ..images import ImageError, normalize_image
from ..concurrency import both
from . import codecs, envelope
from .errors import ProtocolError, reported_as_malformed
from .keys import ID_PATTERN

VERSION = envelope.VERSION
MAX_SIDE = 16384  # no image side beyond this is accepted, whatever the limits

Status = Literal["ok", "no_estimate", "error", "skipped", "stale", "overloaded", "refused"]
# The answers to frames a worker received and dropped without estimating them (its overload policy,
# docs/streaming.md "Overload"): each is an answer the vehicle sees, never a silent loss.
DROP_STATUSES: tuple[str, ...] = ("stale", "overloaded", "refused")
Identifier = Annotated[str, Field(pattern=ID_PATTERN)]
Vector3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Pose = Annotated[list[Annotated[list[float], Field(min_length=4, max_length=4)]], Field(min_length=4, max_length=4)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class CameraModel(_Model):
    """Inline calibration: ``egomotion.camera.Camera`` fields (pixels of the transmitted images, metres)."""

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    width: Annotated[int, Field(gt=0, le=MAX_SIDE)]
    height: Annotated[int, Field(gt=0, le=MAX_SIDE)]

    @classmethod
    def from_camera(cls, camera: Camera) -> "CameraModel":
        return cls(**camera.to_dict())

    def to_camera(self) -> Camera:
        try:
            return Camera.from_dict(self.model_dump())
        except CalibrationError as exc:
            raise ProtocolError("bad_calibration", str(exc)) from None


class ImageInfo(_Model):
    """Where an image is and how it is encoded."""

    encoding: Literal["png", "jpeg", "raw"]
    width: Annotated[int, Field(gt=0, le=MAX_SIDE)]
    height: Annotated[int, Field(gt=0, le=MAX_SIDE)]
    channels: Literal[1, 3]
    blob: str


class ArrayInfo(_Model):
    """Where a mask or depth map is and how it is encoded (at the processing resolution)."""

    encoding: str
    width: Annotated[int, Field(gt=0, le=MAX_SIDE)]
    height: Annotated[int, Field(gt=0, le=MAX_SIDE)]
    blob: str


class FrameHeader(_Model):
    """A stereo frame from a vehicle. Exactly what travels as JSON (plus the envelope's blob table).

    ``camera`` is the calibration inline; ``camera_ref`` names it for later frames (the worker remembers an
    inline calibration under its ``camera_ref`` for that vehicle). At least one of the two is required.
    """

    version: Literal[1] = 1
    kind: Literal["frame"] = "frame"
    vehicle_id: Identifier
    seq: Annotated[int, Field(ge=0)]
    capture_time: float  # seconds (vehicle clock, e.g. UNIX time)
    sent_time: float | None = None  # seconds, vehicle clock, when published
    camera: CameraModel | None = None
    camera_ref: Annotated[str, Field(min_length=1, max_length=128)] | None = None
    left: ImageInfo
    right: ImageInfo

    @model_validator(mode="after")
    def _calibration_present(self) -> "FrameHeader":
        if self.camera is None and self.camera_ref is None:
            raise ValueError("a frame needs 'camera' (inline calibration) or 'camera_ref'")
        return self


def _without_none(data: dict[str, Any], names: tuple[str, ...]) -> dict[str, Any]:
    """``data`` without those of ``names`` that are None: a message without an optional field added later is
    exactly the message of before it, which receivers that predate the field (their schema forbids unknown fields)
    still read."""
    for name in names:
        if name in data and data[name] is None:
            del data[name]
    return data


class RefinedPose(_Model):
    """An earlier pair's pose as the worker's windowed refinement now has it: ``pose`` is ``T(prev_seq -> seq)``,
    replacing what that pair's own answer (and any earlier refinement of it) said."""

    prev_seq: Annotated[int, Field(ge=0)]
    seq: Annotated[int, Field(ge=0)]
    pose: Pose


class ProbationReport(_Model):
    """The check of the vehicle's last swap on the round's frames, which came after it (``adapt_probation``):
    ``rolled_back`` when the swapped-in weights' motions were further from the classical front end's than those of
    the weights before the swap (``pose_swapped`` > ``pose_previous``), ``passed`` otherwise."""

    verdict: Literal["passed", "rolled_back"]
    previous_model_id: str  # the weights before the swap
    swapped_model_id: str  # the weights it swapped in
    pose_previous: Annotated[float, Field(ge=0)]
    pose_swapped: Annotated[float, Field(ge=0)]


class Adaptation(_Model):
    """One background adaptation round of the vehicle's model, from a worker that adapts (``adapt_vehicles``): the
    weights the round started from fine-tuned on the vehicle's recent frames (``first_seq`` on), then judged on its
    last pairs (up to ``last_seq``), which it was not trained on. ``swapped``: the new weights lowered their
    photometric loss enough and the vehicle's answers from this one on use them (``model_id``); ``kept``: they did
    not, the old weights stay; ``failed``: the round broke off (``error``), the old weights stay; ``rolled_back``:
    the round's probation (``probation``) found the last swap's weights worse on the frames after it, and the
    vehicle's answers use the weights from before that swap again (``model_id``; nothing was trained).

    From a worker with probation (``adapt_probation``), the round after a swap first judges that swap on the
    round's frames: ``probation`` (absent when no swap was on probation, or its check could not judge).

    From a worker with the pose check (``adapt_pose_check``): ``pose_before`` / ``pose_after``, the old and the new
    weights' disagreement with the classical front end's motions on the held-back pairs
    (``egomotion.train.online.pose_disagreement``; absent when the check did not run), and, on ``kept``,
    ``kept_reason``: ``photometric`` (the loss did not fall enough), ``pose`` (the new weights' motions were further
    from the classical ones) or ``pose_check_failed`` (the check could not judge; ``error`` says why)."""

    outcome: Literal["swapped", "kept", "failed", "rolled_back"]
    model_id: str  # the weights the vehicle's answers use from now on
    previous_model_id: str  # the weights the round started from
    photometric_before: float | None = None  # the old weights' photometric loss on the held-back pairs
    photometric_after: float | None = None  # the trained weights' on the same pairs
    steps: Annotated[int, Field(ge=0)] = 0
    seconds: Annotated[float, Field(ge=0)] = 0.0
    train_pairs: Annotated[int, Field(ge=0)] = 0
    held_back_pairs: Annotated[int, Field(ge=0)] = 0
    first_seq: Annotated[int, Field(ge=0)] | None = None
    last_seq: Annotated[int, Field(ge=0)] | None = None
    error: str | None = None
    # absent from the report unless set, so that receivers that predate them still read every result
    kept_reason: Literal["photometric", "pose", "pose_check_failed"] | None = None
    pose_before: Annotated[float, Field(ge=0)] | None = None
    pose_after: Annotated[float, Field(ge=0)] | None = None
    probation: ProbationReport | None = None

    @model_serializer(mode="wrap")
    def _without_unsent_fields(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        return _without_none(handler(self), ("kept_reason", "pose_before", "pose_after", "probation"))


class ResultHeader(_Model):
    """The answer to one frame. ``pose`` is ``T(prev_seq -> seq)`` (4x4, row-major, KITTI axes, metres).

    ``accumulated_pose`` is the pose of frame ``seq`` in the camera frame of ``origin_seq`` (the first frame this
    worker paired for the vehicle since the last reset). ``reset`` says the pairing restarted at this frame
    (``reset_reason``: start, sequence gap, calibration change, new owner after a worker change).

    ``stale``, ``overloaded`` and ``refused`` (``DROP_STATUSES``) answer a frame the worker's overload policy
    dropped unestimated: superseded by a newer frame or waited too long (``late_ms`` says how long), pushed out of
    a full queue, or the vehicle is beyond the worker's ``max_vehicles``.

    ``refined_poses``, only from a worker with the windowed refinement on (``window``): the earlier pairs of this
    frame's window, oldest first, with the poses the window refined them to (``RefinedPose``). ``pose`` stays this
    pair's two-frame estimate, sent at once; ``accumulated_pose`` chains the answers' ``pose``s, not the refined
    ones (docs/protocol.md, "Refined poses").

    ``adaptation``, only from a worker that adapts the vehicles' models (``adapt_vehicles``), on the vehicle's
    first answer after a round ended (``Adaptation``); after a ``swapped`` one ``model_id`` is the new weights'.
    """

    version: Literal[1] = 1
    kind: Literal["result"] = "result"
    vehicle_id: Identifier
    seq: Annotated[int, Field(ge=0)] | None  # None only when an undecodable frame hid its sequence number
    prev_seq: Annotated[int, Field(ge=0)] | None = None
    status: Status
    reason: str | None = None
    error_code: str | None = None
    capture_time: float | None = None
    pose: Pose | None = None
    v: Vector3 | None = None
    w: Vector3 | None = None
    accumulated_pose: Pose | None = None
    origin_seq: Annotated[int, Field(ge=0)] | None = None
    inlier_ratio: float | None = None
    inlier_mask: ArrayInfo | None = None
    # The pixels the geometry judged (``Motion.valid_mask``), only from a worker set to send it (``send_valid_mask``):
    # absent from the header otherwise, so that receivers that predate it (their schema forbids unknown fields)
    # still read every result.
    valid_mask: ArrayInfo | None = None
    depth: ArrayInfo | None = None
    # absent from the header unless sent, as valid_mask, so that older receivers still read every result
    refined_poses: list[RefinedPose] | None = None
    # the adaptation round that ended since the vehicle's previous answer, on the first answer after it; absent
    # from the header otherwise, as valid_mask
    adaptation: Adaptation | None = None
    # for ``stale``: how long the frame had waited at the worker when it was dropped (ms, worker clock); absent
    # otherwise, as valid_mask
    late_ms: Annotated[float, Field(ge=0)] | None = None
    timings_ms: dict[str, float] = Field(default_factory=dict)
    worker_id: str
    frontend: str | None = None
    model_id: str | None = None
    reset: bool = False
    reset_reason: str | None = None
    received_time: float | None = None  # worker clock (UNIX seconds)
    published_time: float | None = None  # worker clock (UNIX seconds)

    @model_serializer(mode="wrap")
    def _without_unsent_fields(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        return _without_none(handler(self), ("valid_mask", "refined_poses", "late_ms", "adaptation"))


def _validate(model: type[_Model], data: dict, what: str) -> Any:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or what}: {e['msg']}" for e in exc.errors()[:5])
        raise ProtocolError("malformed", f"{what}: {problems}") from None


def _kind(header: dict, expected: str) -> None:
    if header.get("kind") != expected:
        raise ProtocolError("malformed", f"expected a {expected} message, got kind {header.get('kind')!r}")


# ---------------------------------------------------------------------------------------------------- frames


@dataclass
class FrameLimits:
    """What a worker accepts: message bytes and pixels per image."""

    max_bytes: int = 16 * 1024 * 1024
    max_pixels: int = 4096 * 4096


@dataclass
class Frame:
    """A decoded frame: header and the two ``uint8`` images (HxW grey or HxWx3 RGB)."""

    header: FrameHeader
    left: np.ndarray
    right: np.ndarray


def encode_frame(
    vehicle_id: str,
    seq: int,
    left: np.ndarray,
    right: np.ndarray,
    camera: Camera | None = None,
    camera_ref: str | None = None,
    capture_time: float | None = None,
    encoding: str = "png",
    jpeg_quality: int = 95,
    sent_time: float | None = None,
) -> bytes:
    """Encode a stereo pair (validated by ``egomotion.images.normalize_image``) as a frame message."""
    if encoding not in codecs.IMAGE_ENCODINGS:
        raise ValueError(f"unknown image encoding {encoding!r}; use one of {', '.join(codecs.IMAGE_ENCODINGS)}")
    left = normalize_image(left, "left")
    right = normalize_image(right, "right")
    if left.shape != right.shape:
        raise ImageError(f"left {left.shape} and right {right.shape} images differ in shape")
    if camera is not None and (left.shape[1], left.shape[0]) != camera.size:
        raise ImageError(f"images are {left.shape[1]}x{left.shape[0]}, the camera is {camera.width}x{camera.height}")
    images = {"left": left, "right": right}
    header = FrameHeader(
        vehicle_id=vehicle_id, seq=seq,
        capture_time=time.time() if capture_time is None else float(capture_time),
        sent_time=sent_time, camera=None if camera is None else CameraModel.from_camera(camera), camera_ref=camera_ref,
        **{name: ImageInfo(encoding=encoding, width=img.shape[1], height=img.shape[0],
                           channels=1 if img.ndim == 2 else 3, blob=name) for name, img in images.items()},
    )
    encoded = both(lambda img: codecs.encode_image(img, encoding, jpeg_quality=jpeg_quality), left, right)
    blobs = dict(zip(images, encoded))
    return envelope.pack(header.model_dump(mode="json"), blobs)


def _frame_header(header: dict) -> FrameHeader:
    _kind(header, "frame")
    return _validate(FrameHeader, header, "frame header")


@reported_as_malformed("frame header")
def decode_frame_header(payload: bytes) -> FrameHeader:
    """Only the header (no blob touched, no CRC checked): enough to name a frame that will be skipped."""
    header, _ = envelope.unpack_header(payload)
    header.pop("blobs", None)
    return _frame_header(header)


@reported_as_malformed("frame")
def decode_frame(payload: bytes, limits: FrameLimits | None = None) -> Frame:
    """Decode and validate a frame message; raises ``ProtocolError`` naming the problem."""
    limits = limits or FrameLimits()
    if len(payload) > limits.max_bytes:
        raise ProtocolError("oversized", f"frame is {len(payload)} bytes, the limit is {limits.max_bytes}")
    env = envelope.unpack(payload)
    header = _frame_header(env.header)
    for name in ("left", "right"):
        info: ImageInfo = getattr(header, name)
        if info.width * info.height > limits.max_pixels:
            raise ProtocolError("oversized", f"{name}: {info.width}x{info.height} exceeds the limit of "
                                             f"{limits.max_pixels} pixels")
        if info.blob not in env.blobs:
            raise ProtocolError("malformed", f"{name}: blob '{info.blob}' is not in the message")

    def decode(name: str) -> np.ndarray:
        info: ImageInfo = getattr(header, name)
        return codecs.decode_image(env.blobs[info.blob], info.encoding, info.width, info.height, info.channels, name)

    left, right = both(decode, "left", "right")  # a bad left image is reported before a bad right one
    if left.shape != right.shape:
        raise ProtocolError("wrong_shape", f"left is {header.left.width}x{header.left.height}x{header.left.channels}, "
                                           f"right is {header.right.width}x{header.right.height}x{header.right.channels}")
    if header.camera is not None and (header.camera.width, header.camera.height) != (left.shape[1], left.shape[0]):
        raise ProtocolError("wrong_shape", f"images are {left.shape[1]}x{left.shape[0]}, the inline calibration is "
                                           f"{header.camera.width}x{header.camera.height}")
    return Frame(header, left, right)


# --------------------------------------------------------------------------------------------------- results


@dataclass
class ResultMessage:
    """A decoded result: the header plus lazily decoded inlier mask and depth."""

    header: ResultHeader
    blobs: dict[str, bytes] = field(default_factory=dict, repr=False)
    _cache: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def status(self) -> str:
        return self.header.status

    @property
    def seq(self) -> int | None:
        return self.header.seq

    @property
    def ok(self) -> bool:
        return self.header.status == "ok"

    @property
    def pose(self) -> np.ndarray | None:
        """``T(prev_seq -> seq)`` as a 4x4 float64 array (identity for ``no_estimate``)."""
        return None if self.header.pose is None else np.array(self.header.pose, dtype=np.float64)

    @property
    def refined_poses(self) -> list[tuple[int, int, np.ndarray]]:
        """``(prev_seq, seq, T(prev_seq -> seq))`` of the earlier pairs this answer's window refined (empty when
        the worker does not refine)."""
        return [(r.prev_seq, r.seq, np.array(r.pose, dtype=np.float64)) for r in self.header.refined_poses or ()]

    @property
    def accumulated_pose(self) -> np.ndarray | None:
        p = self.header.accumulated_pose
        return None if p is None else np.array(p, dtype=np.float64)

    def _array(self, name: str) -> np.ndarray | None:
        info: ArrayInfo | None = getattr(self.header, name)
        if info is None:
            return None
        if name not in self._cache:
            if info.blob not in self.blobs:
                raise ProtocolError("malformed", f"{name}: blob '{info.blob}' is not in the message")
            decode = codecs.decode_mask if name in ("inlier_mask", "valid_mask") else codecs.decode_depth
            self._cache[name] = decode(self.blobs[info.blob], info.width, info.height, info.encoding)
        return self._cache[name]

    @property
    def inlier_mask(self) -> np.ndarray | None:
        """bool HxW at the processing resolution (``None`` when not sent)."""
        return self._array("inlier_mask")

    @property
    def valid_mask(self) -> np.ndarray | None:
        """bool HxW: the pixels the geometry judged; the inliers are among them (``None`` when not sent)."""
        return self._array("valid_mask")

    @property
    def depth(self) -> np.ndarray | None:
        """float32 HxW metres at the processing resolution, 0 = invalid (``None`` when not sent)."""
        return self._array("depth")


def pose_list(pose: np.ndarray | None) -> list[list[float]] | None:
    """A 4x4 array as nested JSON lists (float64 survives JSON exactly: ``repr`` round-trips)."""
    return None if pose is None else [[float(x) for x in row] for row in np.asarray(pose, dtype=np.float64)]


@dataclass(frozen=True)
class EncodedDepth:
    """A depth map already encoded for a result (``encode_depth_blob``): the worker encodes it while the geometry of
    the same step still runs (the depth is known once the front end is done)."""

    data: bytes
    encoding: str
    width: int
    height: int


def encode_depth_blob(depth: np.ndarray, encoding: str = "f16-zlib") -> EncodedDepth:
    """``depth`` (H, W metres, 0 = invalid) in a result's depth encoding, for ``encode_result(depth=...)``."""
    height, width = depth.shape
    return EncodedDepth(codecs.encode_depth(depth, encoding), encoding, width, height)


def encode_result(
    header: ResultHeader,
    inlier_mask: np.ndarray | None = None,
    depth: np.ndarray | EncodedDepth | None = None,
    depth_encoding: str = "f16-zlib",
    valid_mask: np.ndarray | None = None,
) -> bytes:
    """Encode a result; the masks and depth (if given; the depth possibly encoded already, then its own encoding
    holds) are added as blobs and described in the header."""
    blobs: dict[str, bytes] = {}
    update: dict[str, Any] = {}
    for name, mask in (("inlier_mask", inlier_mask), ("valid_mask", valid_mask)):
        if mask is not None:
            h, w = mask.shape
            blobs[name] = codecs.encode_mask(mask)
            update[name] = ArrayInfo(encoding="bits-zlib", width=w, height=h, blob=name)
    if depth is not None:
        encoded = depth if isinstance(depth, EncodedDepth) else encode_depth_blob(depth, depth_encoding)
        blobs["depth"] = encoded.data
        update["depth"] = ArrayInfo(encoding=encoded.encoding, width=encoded.width, height=encoded.height,
                                    blob="depth")
    if update:
        header = header.model_copy(update=update)
    return envelope.pack(header.model_dump(mode="json"), blobs)


@reported_as_malformed("result")
def decode_result(payload: bytes) -> ResultMessage:
    """Decode a result message; raises ``ProtocolError`` naming the problem."""
    env = envelope.unpack(payload)
    _kind(env.header, "result")
    header = _validate(ResultHeader, env.header, "result header")
    return ResultMessage(header, env.blobs)
