"""The channels a run shows in Foxglove, and how one frame pair becomes their messages.

Shared by the MCAP recording (:mod:`egomotion.foxglove.recording`) and the live WebSocket server
(:mod:`egomotion.foxglove.live`), so that a recorded run and a live vehicle look the same and one layout
(docs/foxglove-layout.json) shows both. Topics, with their Foxglove schemas:

- ``/camera/left`` (``foxglove.CompressedImage``): the pair's first left image, JPEG;
- ``/egomotion/inliers`` (``foxglove.CompressedImage``): that image at the processing size, inliers green,
  rejected red;
- ``/egomotion/depth`` (``foxglove.RawImage``): depth of that image, ``32FC1`` metres, 0 = no disparity;
- ``/egomotion/pose`` (``foxglove.PoseInFrame``): the left camera's pose after the pair, in ``odom``;
- ``/egomotion/path`` (``foxglove.PosesInFrame``): the estimated path so far, in ``odom``;
- ``/egomotion/ground_truth`` (``foxglove.PosesInFrame``): the ground-truth path so far, where there is one;
- ``/tf`` (``foxglove.FrameTransforms``): ``world -> odom`` (fixed) and ``odom -> camera`` (the pose).

Frames: ``odom`` is the first frame's left camera (KITTI axes: x right, y down, z forward), ``camera`` the current
left camera, ``world`` the same origin turned so that z is up and x forward (what Foxglove's 3D panel expects).
One message per channel per frame pair, all stamped with the time of the pair's second frame (the frame the
pose is of); the images show the pair's first frame, where the inliers and the depth lie.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

LEFT_TOPIC = "/camera/left"
INLIERS_TOPIC = "/egomotion/inliers"
DEPTH_TOPIC = "/egomotion/depth"
POSE_TOPIC = "/egomotion/pose"
PATH_TOPIC = "/egomotion/path"
GROUND_TRUTH_TOPIC = "/egomotion/ground_truth"
TF_TOPIC = "/tf"

WORLD_FRAME = "world"
ODOM_FRAME = "odom"
CAMERA_FRAME = "camera"

# the columns are odom's axes (right, down, forward) in world's (forward, left, up)
WORLD_FROM_ODOM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

DEFAULT_PATH_POSES = 1000  # a path message's poses at most: a long drive is thinned, not cut
JPEG_QUALITY = 90
NANOSECONDS = 1_000_000_000


def topics(ground_truth: bool = True, prefix: str = "") -> list[str]:
    """Every topic a run's channels use (``prefix`` before each, e.g. ``/vehicle-7``)."""
    names = [LEFT_TOPIC, INLIERS_TOPIC, DEPTH_TOPIC, POSE_TOPIC, PATH_TOPIC, TF_TOPIC]
    if ground_truth:
        names.insert(5, GROUND_TRUTH_TOPIC)
    return [prefix + name for name in names]


@dataclass
class PairView:
    """What one frame pair shows. ``pose``: 4x4, the left camera after the pair in the first frame's camera
    frame (KITTI axes, metres). ``left``: the pair's first left image (uint8 HxW or HxWx3 RGB; None where it was
    unreadable: no image messages then); ``inlier_mask`` / ``valid_mask`` / ``depth``: the Motion's maps at the
    processing size (None where not known). ``stamp_s``: seconds on the input's clock. ``ground_truth``: 4x4,
    the ground-truth pose of the same frame in the same frame, or None."""

    pose: np.ndarray
    stamp_s: float
    left: np.ndarray | None = None
    inlier_mask: np.ndarray | None = None
    valid_mask: np.ndarray | None = None
    depth: np.ndarray | None = None
    ground_truth: np.ndarray | None = None


class PathHistory:
    """The poses of a path so far (any objects: the channels keep each pose's message, converted once), in at
    most ``max_poses`` (bounded memory, for a drive of any length): every ``stride``-th pose is kept, the stride
    doubling (and every other kept pose dropped) when they would not fit; :meth:`poses` adds the latest pose, so
    the path always ends where the camera is."""

    def __init__(self, max_poses: int = DEFAULT_PATH_POSES) -> None:
        if max_poses < 2:
            raise ValueError(f"a path needs at least 2 poses, got max_poses={max_poses}")
        self.max_poses = max_poses
        self.stride = 1
        self.count = 0
        self._kept: list[Any] = []
        self._latest: Any = None

    def add(self, pose: Any) -> None:
        if self.count % self.stride == 0:
            self._kept.append(pose)
            if len(self._kept) >= self.max_poses:  # room for the latest beside them
                self._kept = self._kept[::2]
                self.stride *= 2
        self._latest = pose
        self.count += 1

    def poses(self) -> list[Any]:
        if self._latest is None:
            return []
        tail = [] if self._kept and self._kept[-1] is self._latest else [self._latest]
        return self._kept + tail


def stamp(seconds: float) -> Any:
    """``foxglove.Timestamp`` of ``seconds`` (rounded to the nanosecond)."""
    from foxglove.messages import Timestamp

    total = int(round(seconds * NANOSECONDS))
    return Timestamp(total // NANOSECONDS, total % NANOSECONDS)


def quaternion(rotation: np.ndarray) -> Any:
    """``foxglove.Quaternion`` of a 3x3 rotation (the nearest rotation, for a slightly skewed estimate)."""
    from foxglove.messages import Quaternion
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat()
    return Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def pose_message(matrix: np.ndarray) -> Any:
    """``foxglove.Pose`` of a 4x4 pose."""
    from foxglove.messages import Pose, Vector3

    x, y, z = (float(v) for v in matrix[:3, 3])
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=quaternion(matrix[:3, :3]))


def transform_message(parent: str, child: str, matrix: np.ndarray, when: Any) -> Any:
    """``foxglove.FrameTransform``: ``child``'s pose ``matrix`` (4x4) in ``parent``."""
    from foxglove.messages import FrameTransform, Vector3

    x, y, z = (float(v) for v in matrix[:3, 3])
    return FrameTransform(timestamp=when, parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=x, y=y, z=z), rotation=quaternion(matrix[:3, :3]))


def depth_message(depth: np.ndarray, frame_id: str, when: Any) -> Any:
    """``foxglove.RawImage``, ``32FC1``: metres as float32 little-endian, 0 where invalid (NaN / inf too)."""
    from foxglove.messages import RawImage

    metres = np.asarray(depth, dtype=np.float32)
    metres = np.where(np.isfinite(metres) & (metres > 0), metres, 0.0).astype("<f4")
    height, width = metres.shape
    return RawImage(timestamp=when, frame_id=frame_id, width=width, height=height, encoding="32FC1",
                    step=width * 4, data=metres.tobytes())


def jpeg_message(image: np.ndarray, frame_id: str, when: Any) -> Any:
    """``foxglove.CompressedImage`` of a uint8 grey or RGB image, as JPEG."""
    from foxglove.messages import CompressedImage

    from ..protocol.codecs import encode_image

    return CompressedImage(timestamp=when, frame_id=frame_id, format="jpeg",
                           data=encode_image(np.ascontiguousarray(image), "jpeg", JPEG_QUALITY))


class RunChannels:
    """The channels of one run (or one vehicle) in a Foxglove ``context``, and their paths so far.

    ``prefix`` goes before every topic and frame id (``/vehicle-7/egomotion/pose``, ``vehicle-7/odom``), so that
    one live server can show several vehicles; empty for a recording. ``ground_truth``: whether the
    ground-truth channel exists. :meth:`log` is called from one thread at a time."""

    def __init__(self, context: Any, prefix: str = "", ground_truth: bool = False,
                 max_path_poses: int = DEFAULT_PATH_POSES) -> None:
        from foxglove.channels import (
            CompressedImageChannel,
            FrameTransformsChannel,
            PoseInFrameChannel,
            PosesInFrameChannel,
            RawImageChannel,
        )

        self.prefix = prefix.rstrip("/")
        frame_prefix = self.prefix.lstrip("/")
        self.world, self.odom, self.camera = (f"{frame_prefix}/{name}" if frame_prefix else name
                                              for name in (WORLD_FRAME, ODOM_FRAME, CAMERA_FRAME))
        p = self.prefix
        self.left = CompressedImageChannel(p + LEFT_TOPIC, context=context)
        self.inliers = CompressedImageChannel(p + INLIERS_TOPIC, context=context)
        self.depth = RawImageChannel(p + DEPTH_TOPIC, context=context)
        self.pose = PoseInFrameChannel(p + POSE_TOPIC, context=context)
        self.path = PosesInFrameChannel(p + PATH_TOPIC, context=context)
        self.ground_truth = PosesInFrameChannel(p + GROUND_TRUTH_TOPIC, context=context) if ground_truth else None
        self.tf = FrameTransformsChannel(p + TF_TOPIC, context=context)
        self.estimated_path = PathHistory(max_path_poses)
        self.true_path = PathHistory(max_path_poses)
        for path in (self.estimated_path, self.true_path):  # both begin at the first frame: odom's origin
            path.add(pose_message(np.eye(4)))
        self._world_from_odom = np.eye(4)
        self._world_from_odom[:3, :3] = WORLD_FROM_ODOM

    def channels(self) -> list[Any]:
        return [c for c in (self.left, self.inliers, self.depth, self.pose, self.path, self.ground_truth, self.tf)
                if c is not None]

    def watched(self) -> bool:
        """Whether any sink (a recording, a connected client's subscription) takes an image channel: the images
        are encoded only then."""
        return any(c.has_sinks() for c in (self.left, self.inliers, self.depth))

    def log(self, pair: PairView) -> None:
        """One message on each channel for ``pair`` (the images only where ``pair.left`` / the maps are known,
        the ground truth only where the channel exists and ``pair.ground_truth`` is given)."""
        from foxglove.messages import FrameTransforms, PoseInFrame, PosesInFrame

        when = stamp(pair.stamp_s)
        log_time = int(round(pair.stamp_s * NANOSECONDS))
        pose = pose_message(pair.pose)
        self.estimated_path.add(pose)
        if pair.left is not None and self.watched():
            self._log_images(pair, when, log_time)
        self.pose.log(PoseInFrame(timestamp=when, frame_id=self.odom, pose=pose), log_time=log_time)
        self.path.log(PosesInFrame(timestamp=when, frame_id=self.odom, poses=self.estimated_path.poses()),
                      log_time=log_time)
        if self.ground_truth is not None and pair.ground_truth is not None:
            self.true_path.add(pose_message(pair.ground_truth))
            self.ground_truth.log(PosesInFrame(timestamp=when, frame_id=self.odom, poses=self.true_path.poses()),
                                  log_time=log_time)
        self.tf.log(FrameTransforms(transforms=[
            transform_message(self.world, self.odom, self._world_from_odom, when),
            transform_message(self.odom, self.camera, pair.pose, when),
        ]), log_time=log_time)

    def _log_images(self, pair: PairView, when: Any, log_time: int) -> None:
        from ..evaluation.plots import inlier_overlay
        from ..images import resize

        self.left.log(jpeg_message(pair.left, self.camera, when), log_time=log_time)
        if pair.inlier_mask is not None:
            # drawn at the mask's own size (the processing size): all it says, for a fraction of the work
            height, width = pair.inlier_mask.shape
            overlay = inlier_overlay(resize(pair.left, width, height), pair.inlier_mask, pair.valid_mask)
            self.inliers.log(jpeg_message(overlay, self.camera, when), log_time=log_time)
        if pair.depth is not None:
            self.depth.log(depth_message(pair.depth, self.camera, when), log_time=log_time)

    def close(self) -> None:
        for channel in self.channels():
            channel.close()
