"""ROS recordings: a ROS 2 bag (a folder with ``metadata.yaml``, sqlite3 or MCAP storage), a ROS 1 ``.bag`` or a
bare ``.mcap``, read with ``rosbags`` (pure Python, no ROS needed).

Images come from ``sensor_msgs/Image`` (mono8, mono16, rgb8, bgr8, rgba8, bgra8) or ``sensor_msgs/CompressedImage``
topics, each with its ``sensor_msgs/CameraInfo`` beside it by ROS's convention (``<ns>/image_raw``,
``<ns>/image_rect`` or their ``/compressed``, and ``<ns>/camera_info``). A bag with one left/right pair of image
topics (names that differ by left/right, l/r or 0/1) needs no flags. Left and right are paired by header stamp
(:mod:`egomotion.data.pairing`); the frames are numbered 0..N-1 in time order and stamped with the left header's
time in seconds. ``image_rect`` topics are taken as rectified (the camera from ``P``); raw ones are rectified with
their camera_info's K, D, R, P as image_proc does (:mod:`egomotion.data.rectify`).
"""
from __future__ import annotations

import os
import re
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..images import ImageError, check_frame_pixels, normalize_image
from .base import InputError
from .calibration import CalibrationFileError, StereoCalibration, camera_info, rectified_camera
from .frames import FrameSequence
from .kitti import confined
from .pairing import checked_pairing, unpaired_warning
from .rectify import rectification

IMAGE_TYPES = {"sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"}
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
_SIDES = [("left", "right", "word"), ("Left", "Right", "word"), ("LEFT", "RIGHT", "word"), ("l", "r", "exact"),
          ("L", "R", "exact"), ("0", "1", "suffix")]


def is_bag(path: Path) -> bool:
    """A ROS 2 bag folder, a ROS 1 ``.bag`` or an ``.mcap`` file."""
    return (path.is_dir() and (path / "metadata.yaml").is_file()) or (
        path.is_file() and path.suffix.lower() in (".bag", ".mcap", ".db3"))


def _reader(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    # a bag without embedded message definitions (older sqlite3 bags) is read with ROS 2 Humble's types
    return AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))


def _open(path: Path, confine_to: Path | None = None):
    """The bag open for reading, every file of it (a ROS 2 bag's storage files too) checked to lie inside
    ``confine_to`` (links followed) first."""
    confined(path, confine_to)
    if confine_to is not None and path.is_dir():
        for part in path.iterdir():
            confined(part, confine_to)
    reader = _reader(path)
    try:
        reader.open()
    except Exception as exc:  # rosbags raises its own errors (and OSError, KeyError) for a broken bag
        raise InputError(f"{path}: not a readable ROS bag ({type(exc).__name__}: {exc})") from None
    return reader


def header_stamp_ns(data: bytes | memoryview, ros2: bool) -> int:
    """The header stamp (ns) of a serialized message that starts with a ``std_msgs/Header`` (Image,
    CompressedImage), read without deserializing the image data."""
    raw = bytes(data[:16])
    if ros2:  # CDR: 4-byte encapsulation (byte 1: 0 big-, 1 little-endian), then stamp.sec int32, nanosec uint32
        order = "<" if raw[1] == 1 else ">"
        sec, nsec = struct.unpack_from(f"{order}iI", raw, 4)
    else:  # ROS 1: seq uint32, then stamp secs, nsecs uint32, little-endian
        sec, nsec = struct.unpack_from("<II", raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


def decode_image(message, name: str, max_pixels: int | None = None) -> np.ndarray:
    """A deserialized Image or CompressedImage as ``uint8`` HxW or HxWx3 RGB."""
    import cv2

    if hasattr(message, "format"):  # CompressedImage
        data = np.asarray(message.data, dtype=np.uint8)
        if max_pixels is not None:
            from ..image_headers import declared_image_size

            check_frame_pixels(declared_image_size(data[:65536].tobytes()), max_pixels, name)
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if image is None:
            raise ImageError(f"{name}: compressed image ({message.format}) is not decodable")
        return normalize_image(image, name, bgr=True)
    width, height, step, encoding = int(message.width), int(message.height), int(message.step), message.encoding
    if max_pixels is not None:
        check_frame_pixels((width, height), max_pixels, name)
    channels = {"mono8": (1, np.uint8), "8UC1": (1, np.uint8), "mono16": (1, np.uint16), "16UC1": (1, np.uint16),
                "rgb8": (3, np.uint8), "bgr8": (3, np.uint8), "rgba8": (4, np.uint8), "bgra8": (4, np.uint8),
                "8UC3": (3, np.uint8)}.get(encoding)
    if channels is None:
        raise ImageError(f"{name}: image encoding {encoding!r} is not supported (expected mono8, mono16, rgb8, bgr8, "
                         f"rgba8, bgra8, or a CompressedImage)")
    count, dtype = channels
    data = np.asarray(message.data, dtype=np.uint8)
    itemsize = np.dtype(dtype).itemsize
    if step < width * count * itemsize or data.size < step * height:
        raise ImageError(f"{name}: {encoding} image {width}x{height} with step {step} holds {data.size} bytes, "
                         f"expected {step * height}")
    rows = data[:step * height].reshape(height, step)[:, :width * count * itemsize]
    pixels = rows.view(np.dtype(dtype).newbyteorder(">" if message.is_bigendian else "<")) if itemsize > 1 else rows
    image = pixels.reshape(height, width, count).astype(dtype)
    if encoding in ("rgb8", "rgba8"):
        image = image[:, :, :3][:, :, ::-1]  # to BGR, normalize_image makes it RGB
    return normalize_image(image, name, bgr=count >= 3)


def namespace(topic: str) -> str:
    """The camera namespace of an image topic: ``/stereo/left`` for ``/stereo/left/image_raw(/compressed)``."""
    base = topic[:-len("/compressed")] if topic.endswith("/compressed") else topic
    return base.rsplit("/", 1)[0]


def _partner(left: str, topics: set[str]) -> str | None:
    """The topic named like ``left`` with its left side word (a name segment ``left``/``l``, ``cam0``,
    ``left_camera``...) made the right one, if the bag has it."""
    segments = re.split(r"([/_])", left)
    for k, segment in enumerate(segments):
        for a, b, how in _SIDES:
            if how == "exact" and segment == a:
                changed = b
            elif how == "suffix" and segment.endswith(a) and len(segment) > len(a):
                changed = segment[:-len(a)] + b
            elif how == "word" and (segment == a or segment.startswith(a) or segment.endswith(a)):
                changed = segment.replace(a, b, 1) if segment.startswith(a) else segment[:-len(a)] + b
            else:
                continue
            candidate = "".join(segments[:k] + [changed] + segments[k + 1:])
            if candidate in topics:
                return candidate
    return None


def find_pair(image_topics: list[str]) -> list[tuple[str, str]]:
    """The (left, right) pairs among ``image_topics``: names alike but for left/right, l/r or 0/1."""
    topics = set(image_topics)
    return sorted({(t, p) for t in image_topics if (p := _partner(t, topics)) is not None})


@dataclass
class BagStore:
    """The image messages of a bag: ``left[k]``/``right[k]`` are (topic, bag time ns, header stamp ns). A reader
    is opened on first use in each process (a forked child opens its own) and shared by its threads."""

    path: Path
    left: list[tuple[str, int, int]]
    right: list[tuple[str, int, int]]
    max_pixels: int | None = None
    confine_to: Path | None = None  # checked again whenever a process opens the bag
    _state: dict = field(default_factory=dict, repr=False, compare=False)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_state": {}}

    def read(self, k: int, right: bool) -> np.ndarray:
        topic, time_ns, stamp_ns = (self.right if right else self.left)[k]
        name = f"{topic} at {stamp_ns / 1e9:.6f} s"
        state = self._state
        if state.get("pid") != os.getpid():
            state.clear()
            state.update(pid=os.getpid(), lock=threading.Lock(), reader=None)
        with state["lock"]:
            if state["reader"] is None:
                state["reader"] = _open(self.path, self.confine_to)
            reader = state["reader"]
            connections = [c for c in reader.connections if c.topic == topic]
            for connection, _, data in reader.messages(connections, start=time_ns, stop=time_ns + 1):
                if header_stamp_ns(data, reader.is2) == stamp_ns:
                    try:
                        message = reader.deserialize(data, connection.msgtype)
                    except Exception as exc:  # noqa: BLE001 - a corrupt message is one unreadable frame
                        raise ImageError(f"{name}: message not deserializable ({exc})") from None
                    break
            else:
                raise ImageError(f"{name}: message not found in the bag")
        return decode_image(message, name, self.max_pixels)


def _info(reader, connection, where: str):
    for _, _, data in reader.messages([connection]):
        message = reader.deserialize(data, connection.msgtype)
        values = {}
        for name in ("k", "d", "r", "p", "width", "height", "distortion_model"):
            value = getattr(message, name, getattr(message, name.upper(), None))  # ROS 1 spells K, D, R, P
            values[name] = value if isinstance(value, (str, int)) or value is None else np.asarray(value).tolist()
        if not any(values["r"] or [0]):
            values["r"] = None  # an all-zero R: a driver that leaves it unset (monocular, unrectified)
        if not any(values["k"] or [0]):
            raise CalibrationFileError(f"{where} is uncalibrated (K is all zeros): calibrate the cameras first")
        return camera_info(values, where)
    raise InputError(f"{where} has no messages (expected the CameraInfo of the images beside it)")


def open_bag(path: str | Path, left_topic: str | None = None, right_topic: str | None = None,
             confine_to: str | Path | None = None, max_pixels: int | None = None) -> FrameSequence:
    """The stereo sequence in the bag at ``path`` (see the module doc). ``InputError`` names what was expected and
    what was found: the image topics when no pair (or several) is found, a missing CameraInfo, unpaired frames."""
    path = Path(path)
    inside = None if confine_to is None else Path(confine_to).resolve()
    reader = _open(path, inside)
    try:
        by_topic = {c.topic: c for c in reader.connections}
        images = sorted(t for t, c in by_topic.items() if c.msgtype in IMAGE_TYPES)
        found = ", ".join(f"{t} ({by_topic[t].msgtype.rsplit('/', 1)[-1]})" for t in images) or "none"
        for flag, topic in (("--left-topic", left_topic), ("--right-topic", right_topic)):
            if topic is not None and topic not in images:
                raise InputError(f"{flag} {topic}: no such image topic in {path.name} (image topics: {found})")
        if left_topic is None or right_topic is None:
            pairs = find_pair(images)
            if left_topic is not None:
                pairs = [p for p in pairs if p[0] == left_topic]
            if right_topic is not None:
                pairs = [p for p in pairs if p[1] == right_topic]
            if len(pairs) != 1:
                what = "no left/right pair" if not pairs else f"{len(pairs)} left/right pairs"
                raise InputError(f"{path.name}: {what} of image topics found (image topics: {found}); "
                                 f"name them with --left-topic and --right-topic")
            left_topic, right_topic = pairs[0]
        infos = {}
        for side, topic in (("left", left_topic), ("right", right_topic)):
            info_topic = f"{namespace(topic)}/camera_info"
            connection = by_topic.get(info_topic)
            if connection is None or connection.msgtype != INFO_TYPE:
                others = ", ".join(t for t, c in by_topic.items() if c.msgtype == INFO_TYPE) or "none"
                raise InputError(f"no CameraInfo beside {topic} (expected {info_topic}; CameraInfo topics in "
                                 f"{path.name}: {others})")
            infos[side] = _info(reader, connection, info_topic)
        stamps: dict[str, list[tuple[int, int]]] = {left_topic: [], right_topic: []}
        for connection, time_ns, data in reader.messages([by_topic[left_topic], by_topic[right_topic]]):
            stamps[connection.topic].append((header_stamp_ns(data, reader.is2), time_ns))
        kind = "ros2" if reader.is2 else "ros1"
    finally:
        reader.close()
    left = sorted(set(stamps[left_topic]))
    right = sorted(set(stamps[right_topic]))
    pairing = checked_pairing([s for s, _ in left], [s for s, _ in right], left_topic, right_topic)
    left_items = [(left_topic, left[i][1], left[i][0]) for i, _ in pairing.pairs]
    right_items = [(right_topic, right[j][1], right[j][0]) for _, j in pairing.pairs]
    store = BagStore(path, left_items, right_items, max_pixels, inside)
    size = (infos["left"].size or (None, None))
    if None in size:
        first = store.read(0, False)
        size = (first.shape[1], first.shape[0])
    source = f"{path.name} {namespace(left_topic)}/camera_info, {namespace(right_topic)}/camera_info"
    if "image_rect" in left_topic and "image_rect" in right_topic:
        calib = StereoCalibration(rectified_camera(infos["left"].P, infos["left"].size),
                                  rectified_camera(infos["right"].P, infos["right"].size), source=source)
    else:
        calib = StereoCalibration(infos["left"], infos["right"], source=source)
    rect = rectification(calib, tuple(size))
    count = len(pairing.pairs)
    return FrameSequence(
        path, path.stem if path.is_file() else path.name, store, list(range(count)), list(range(count)), rect,
        timestamps=[s / 1e9 for _, _, s in left_items], gt_poses=None,
        meta={"input": kind if path.suffix.lower() != ".mcap" else "mcap", "left_topic": left_topic,
              "right_topic": right_topic, "rectification": rect.how,
              "unpaired": {"left": len(pairing.left_only), "right": len(pairing.right_only)},
                               "warnings": unpaired_warning(pairing)})
