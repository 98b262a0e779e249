"""Copies of one KITTI clip in the input formats the readers take, written with the real libraries (rosbags'
writers, OpenCV's FileStorage, PNG files), and the same clip made raw by a known distortion and rotation."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from egomotion.camera import Camera
from egomotion.data.kitti import KittiSequence, open_kitti_sequence
from egomotion.poses import write_kitti_poses

CLIP_FRAMES = 8  # enough pairs to compare poses, few enough for a test of seconds
STAMP0_NS = 1_700_000_000_000_000_000  # a plausible wall-clock start for the bags
PERIOD_NS = 100_000_000  # KITTI's 10 Hz


@dataclass
class Clip:
    """A KITTI-layout clip at a small size: ``root/sequences/00``, its frames and camera."""

    root: Path
    sequence: KittiSequence
    lefts: list[np.ndarray]
    rights: list[np.ndarray]

    @property
    def camera(self) -> Camera:
        return self.sequence.camera

    def P(self, right: bool) -> np.ndarray:
        cam = self.camera
        P = np.array([[cam.fx, 0, cam.cx, 0], [0, cam.fy, cam.cy, 0], [0, 0, 1, 0]], dtype=np.float64)
        if right:
            P[0, 3] = -cam.fx * cam.baseline
        return P

    def stamps_ns(self) -> list[int]:
        return [STAMP0_NS + k * PERIOD_NS for k in range(len(self.lefts))]


def make_clip(sample_root: Path, out: Path, frames: int, size: tuple[int, int] = (448, 128)) -> Clip:
    """The first ``frames`` frames of the bundled sample resized to ``size``, as a KITTI root at ``out``
    (sequence 00, calib.txt scaled like the images, times.txt at 10 Hz, ground truth)."""
    sample = open_kitti_sequence(sample_root, "06").truncated(frames)
    camera = sample.camera.scaled(*size)
    seq = out / "sequences" / "00"
    for folder in ("image_0", "image_1"):
        (seq / folder).mkdir(parents=True, exist_ok=True)
    lefts, rights = [], []
    for i in range(len(sample)):
        frame = sample.frame(i)
        left = cv2.resize(frame.left, size, interpolation=cv2.INTER_AREA)
        right = cv2.resize(frame.right, size, interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(seq / "image_0" / f"{i:06d}.png"), left)
        cv2.imwrite(str(seq / "image_1" / f"{i:06d}.png"), right)
        lefts.append(left)
        rights.append(right)
    rows = []
    for name, tx in (("P0", 0.0), ("P1", -camera.fx * camera.baseline)):
        P = [camera.fx, 0, camera.cx, tx, 0, camera.fy, camera.cy, 0, 0, 0, 1, 0]
        rows.append(f"{name}: " + " ".join(f"{v:.12e}" for v in P))
    (seq / "calib.txt").write_text("\n".join(rows) + "\n")
    (seq / "times.txt").write_text("".join(f"{k * PERIOD_NS / 1e9:.6e}\n" for k in range(len(lefts))))
    (out / "poses").mkdir(exist_ok=True)
    write_kitti_poses(out / "poses" / "00.txt", sample.gt_poses)
    return Clip(out, open_kitti_sequence(out, "00"), lefts, rights)


@dataclass(frozen=True)
class RawModel:
    """How a raw camera differs from the rectified one: its own intrinsics ``K``, distortion ``D`` of ``model``
    (OpenCV's plumb_bob, or equidistant) and the rotation ``R`` from it to the rectified frame."""

    K: np.ndarray
    D: np.ndarray
    R: np.ndarray
    model: str = "plumb_bob"


def raw_models(clip: Clip, model: str = "plumb_bob") -> tuple[RawModel, RawModel]:
    """A known distortion and a small rotation (about half a degree) per camera."""
    cam = clip.camera
    rotations = [cv2.Rodrigues(np.array(v))[0] for v in ([0.004, -0.006, 0.003], [-0.005, 0.007, -0.002])]
    K = [np.array([[cam.fx * f, 0, cam.cx + dx], [0, cam.fy * f, cam.cy + dy], [0, 0, 1]])
         for f, dx, dy in ((1.03, 3.0, -2.0), (1.02, -2.5, 1.5))]
    if model == "equidistant":
        D = [np.array([0.06, -0.02, 0.004, 0.0]), np.array([0.05, -0.015, 0.003, 0.0])]
    else:
        D = [np.array([-0.12, 0.05, 0.0008, -0.0006, 0.0]), np.array([-0.10, 0.04, -0.0005, 0.0007, 0.0])]
    return tuple(RawModel(K[k], D[k], rotations[k], model) for k in range(2))


def distort(image: np.ndarray, raw: RawModel, P: np.ndarray) -> np.ndarray:
    """The raw image that rectifies (K, D, R, P as image_proc) to ``image``: each raw pixel samples the rectified
    image where its ray lands."""
    h, w = image.shape[:2]
    grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1).reshape(-1, 1, 2)
    if raw.model == "equidistant":
        rect = cv2.fisheye.undistortPoints(grid, raw.K, raw.D.reshape(4, 1), R=raw.R, P=P[:, :3],
                                           criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10))
    else:
        rect = cv2.undistortPoints(grid, raw.K, raw.D, R=raw.R, P=P[:, :3],
                                   criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10))
    maps = rect.reshape(h, w, 2).astype(np.float32)
    return cv2.remap(image, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def write_bag(clip: Clip, out: Path, kind: str = "sqlite3", raw: tuple[RawModel, RawModel] | None = None,
              ns: tuple[str, str] = ("/stereo/left", "/stereo/right"), image: str = "image_raw",
              right_every: int = 1, compressed: bool = False, info: bool = True, skip_right: tuple[int, ...] = (),
              info_raw: tuple[RawModel, RawModel] | None = None) -> Path:
    """The clip as a bag at ``out``: ``kind`` ``sqlite3`` or ``mcap`` (ROS 2), ``ros1``; mono8 Images (or PNG
    CompressedImages) on ``<ns>/<image>`` with CameraInfo on ``<ns>/camera_info`` (raw: the images distorted and
    the CameraInfo K/D/R/P of ``raw``; else K = P's, no distortion). ``right_every``: only every n-th right frame
    (a slower right camera); ``skip_right``: right frames left out (dropped); ``info_raw``: the CameraInfo of another
    (wrong) calibration than the one the images were made raw with."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = kind == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = store.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Image, Compressed = T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/CompressedImage"]
    Info = T["sensor_msgs/msg/CameraInfo"]
    RegionOfInterest = T["sensor_msgs/msg/RegionOfInterest"]
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr

    def header(stamp: int, frame: str, seq: int):
        time = Time(sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000)
        return Header(seq=seq, stamp=time, frame_id=frame) if ros1 else Header(stamp=time, frame_id=frame)

    def camera_info(stamp: int, side: int, seq: int):
        P = clip.P(side == 1)
        K, D, R, model = P[:, :3], np.zeros(5), np.eye(3), "plumb_bob"
        said = info_raw or raw
        if said is not None:
            K, D, R, model = said[side].K, said[side].D, said[side].R, said[side].model
        h, w = clip.lefts[0].shape
        roi = RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        fields = dict(header=header(stamp, f"cam{side}", seq), height=h, width=w, distortion_model=model,
                      binning_x=0, binning_y=0, roi=roi)
        arrays = {"d": np.asarray(D, float), "k": K.reshape(-1).astype(float), "r": R.reshape(-1).astype(float),
                  "p": P.reshape(-1).astype(float)}
        fields.update({(k.upper() if ros1 else k): v for k, v in arrays.items()})
        return Info(**fields)

    def image_message(pixels: np.ndarray, stamp: int, side: int, seq: int):
        if compressed:
            ok, png = cv2.imencode(".png", pixels)
            return Compressed(header=header(stamp, f"cam{side}", seq), format="mono8; png compressed",
                              data=np.frombuffer(png.tobytes(), dtype=np.uint8))
        h, w = pixels.shape
        return Image(header=header(stamp, f"cam{side}", seq), height=h, width=w, encoding="mono8", is_bigendian=0,
                     step=w, data=np.ascontiguousarray(pixels).reshape(-1))

    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    suffix = "/compressed" if compressed else ""
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(out)
        add = lambda topic, msgtype: writer.add_connection(topic, msgtype, typestore=store)  # noqa: E731
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3)
        add = lambda topic, msgtype: writer.add_connection(topic, msgtype, typestore=store)  # noqa: E731
    with writer:
        images = [add(f"{n}/{image}{suffix}", image_type) for n in ns]
        infos = [add(f"{n}/camera_info", "sensor_msgs/msg/CameraInfo") for n in ns] if info else []
        for k, stamp in enumerate(clip.stamps_ns()):
            for side, pixels in ((0, clip.lefts[k]), (1, clip.rights[k])):
                if side == 1 and (k % right_every or k in skip_right):
                    continue
                if raw is not None:
                    pixels = distort(pixels, raw[side], clip.P(side == 1))
                writer.write(images[side], stamp + 1000, serialize(image_message(pixels, stamp, side, k), image_type))
                if infos:
                    writer.write(infos[side], stamp + 2000,
                                 serialize(camera_info(stamp, side, k), "sensor_msgs/msg/CameraInfo"))
    return out


def write_euroc(clip: Clip, out: Path, raw: tuple[RawModel, RawModel] | None = None,
                ground_truth: bool = True) -> Path:
    """The clip as a EuRoC/ASL folder: ``mav0/cam0``, ``mav0/cam1`` (data.csv, data/, sensor.yaml with T_BS:
    cam0 at the body, cam1 a baseline to its right) and the ground truth of the body (= cam0) in
    ``state_groundtruth_estimate0``, at twice the frame rate."""
    from scipy.spatial.transform import Rotation, Slerp

    cam = clip.camera
    stamps = clip.stamps_ns()
    for side in (0, 1):
        folder = out / "mav0" / f"cam{side}"
        (folder / "data").mkdir(parents=True)
        rows = ["#timestamp [ns],filename"]
        for k, stamp in enumerate(stamps):
            pixels = (clip.lefts, clip.rights)[side][k]
            cv2.imwrite(str(folder / "data" / f"{stamp}.png"), pixels)
            rows.append(f"{stamp},{stamp}.png")
        (folder / "data.csv").write_text("\n".join(rows) + "\n")
        T_BS = np.eye(4)
        T_BS[0, 3] = side * cam.baseline
        # every digit: the poses must match the KITTI run's to 1e-6, and a pair's rounding in the camera grows
        # along the prior chain
        fu, fv, cu, cv = cam.fx, cam.fy, cam.cx, cam.cy
        (folder / "sensor.yaml").write_text(
            "sensor_type: camera\ncomment: a copy of a KITTI clip\n"
            f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{', '.join(f'{v:.17g}' for v in T_BS.reshape(-1))}]\n"
            f"rate_hz: 10\nresolution: [{clip.lefts[0].shape[1]}, {clip.lefts[0].shape[0]}]\n"
            f"camera_model: pinhole\nintrinsics: [{fu:.17g}, {fv:.17g}, {cu:.17g}, {cv:.17g}]\n"
            "distortion_model: radial-tangential\ndistortion_coefficients: [0.0, 0.0, 0.0, 0.0]\n")
    if ground_truth:
        gt = np.linalg.inv(clip.sequence.gt_poses[0]) @ clip.sequence.gt_poses
        times = np.asarray(stamps, dtype=np.float64)
        fine = np.linspace(times[0], times[-1], 2 * len(times) - 1)
        rotations = Slerp(times, Rotation.from_matrix(gt[:, :3, :3]))(fine).as_quat()  # x y z w
        positions = np.stack([np.interp(fine, times, gt[:, k, 3]) for k in range(3)], 1)
        folder = out / "mav0" / "state_groundtruth_estimate0"
        folder.mkdir(parents=True)
        lines = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []"]
        for t, p, q in zip(fine, positions, rotations):
            values = (*p, q[3], q[0], q[1], q[2])  # EuRoC's w x y z order
            lines.append(f"{int(round(t))}," + ",".join(f"{v:.9f}" for v in values))
        (folder / "data.csv").write_text("\n".join(lines) + "\n")
    return out


def write_stereo_folder(clip: Clip, out: Path, names: str = "frames") -> Path:
    """The clip as ``left/`` and ``right/`` PNGs: ``names`` ``frames`` (frame_0.png ... frame_10.png, the same on both
    sides: natural sort) or ``stamps`` (the left's and right's own names with a ns timestamp in them)."""
    for side, images in (("left", clip.lefts), ("right", clip.rights)):
        (out / side).mkdir(parents=True)
        for k, (pixels, stamp) in enumerate(zip(images, clip.stamps_ns())):
            name = f"frame_{k}.png" if names == "frames" else f"{side}_{stamp}.png"
            cv2.imwrite(str(out / side / name), pixels)
    return out


def write_opencv_calibration(clip: Clip, path: Path, raw: tuple[RawModel, RawModel] | None = None,
                             with_rectification: bool = True) -> Path:
    """OpenCV stereo calibration output (FileStorage): M1 D1 M2 D2 R T, and R1 R2 P1 P2 unless
    ``with_rectification`` is False. Without ``raw``: the clip's own rectified camera."""
    cam = clip.camera
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    K = clip.P(False)[:, :3]
    models = raw or (RawModel(K, np.zeros(5), np.eye(3)), RawModel(K, np.zeros(5), np.eye(3)))
    storage.write("image_width", clip.lefts[0].shape[1])
    storage.write("image_height", clip.lefts[0].shape[0])
    storage.write("M1", models[0].K)
    storage.write("D1", models[0].D.reshape(1, -1))
    storage.write("M2", models[1].K)
    storage.write("D2", models[1].D.reshape(1, -1))
    # raw camera k's frame rotated by R_k is the rectified one; the right rectified camera sits a baseline to the right
    R = models[1].R.T @ models[0].R
    T = models[1].R.T @ np.array([-cam.baseline, 0.0, 0.0])
    storage.write("R", R)
    storage.write("T", T.reshape(3, 1))
    if with_rectification:
        storage.write("R1", models[0].R)
        storage.write("R2", models[1].R)
        storage.write("P1", clip.P(False))
        storage.write("P2", clip.P(True))
    storage.release()
    return path


def run(data: Path, out: Path, *flags: str) -> int:
    """``egomotion run --data DATA --size 448x128 --out OUT --quiet FLAGS``: the exit code."""
    from egomotion.cli import main

    return main(["run", "--data", str(data), "--size", "448x128", "--out", str(out), "--quiet", *flags])


def clip_and_run(sample_root: Path, tmp_path_factory) -> tuple[Clip, Path]:
    """A clip of ``CLIP_FRAMES`` frames and the output folder of its KITTI-layout run (for a module fixture)."""
    clip = make_clip(sample_root, tmp_path_factory.mktemp("clip") / "kitti", CLIP_FRAMES)
    out = tmp_path_factory.mktemp("kitti_run")
    assert run(clip.root, out) == 0
    return clip, out
