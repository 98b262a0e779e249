"""EuRoC / ASL folders: ``mav0/cam0`` (left) and ``mav0/cam1`` (right), each ``data.csv`` (``#timestamp [ns],
filename``), ``data/`` and ``sensor.yaml`` (``T_BS``, ``intrinsics``, ``distortion_model``, ``resolution``), and
where present ``mav0/state_groundtruth_estimate0/data.csv`` (the body's pose in the world, for the metrics).

The cameras are rectified from their ``T_BS`` (cam1's pose relative to cam0) with OpenCV's stereo rectification;
the ground truth, interpolated at the frames' stamps, is the left rectified camera's pose
``T_WB(t) T_BS(cam0) R1^T``. Frame numbers are positions 0..N-1; timestamps are the csv's ns in seconds.
"""
from __future__ import annotations

import csv
import logging
from pathlib import Path

import numpy as np

from .base import InputError
from .calibration import CalibrationFileError, CameraModel, StereoCalibration, distortion_model, matrix
from .frames import FileStore, FrameSequence
from .kitti import confined
from .pairing import checked_pairing, unpaired_warning
from .rectify import rectification

log = logging.getLogger(__name__)


def is_euroc(path: Path) -> bool:
    """A EuRoC/ASL folder: ``mav0/cam0`` (or ``path`` is ``mav0`` itself)."""
    return path.is_dir() and ((path / "mav0" / "cam0").is_dir() or (path.name == "mav0" and (path / "cam0").is_dir()))


def _camera(folder: Path, inside: Path | None) -> tuple[CameraModel, np.ndarray, list[int], list[Path]]:
    import yaml

    sensor, table = folder / "sensor.yaml", folder / "data.csv"
    for needed in (sensor, table):
        if not confined(needed, inside).is_file():
            raise InputError(f"EuRoC camera folder {folder} has no {needed.name} (expected data.csv and sensor.yaml)")
    where = f"{folder.name}/sensor.yaml"
    try:
        data = yaml.safe_load(sensor.read_text())
    except yaml.YAMLError as exc:
        raise CalibrationFileError(f"{where}: not valid YAML ({str(exc).splitlines()[0]})") from None
    missing = [k for k in ("T_BS", "intrinsics", "distortion_coefficients", "resolution") if k not in (data or {})]
    if missing:
        raise CalibrationFileError(f"{where} has no {', '.join(missing)} (expected EuRoC's sensor.yaml)")
    T_BS = data["T_BS"]
    T_BS = matrix(T_BS.get("data") if isinstance(T_BS, dict) else T_BS, (4, 4), "T_BS", where)
    fu, fv, cu, cv = matrix(data["intrinsics"], (4,), "intrinsics", where)
    model = CameraModel(np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1.0]]),
                        np.asarray(data["distortion_coefficients"], dtype=np.float64).reshape(-1),
                        distortion_model(data.get("distortion_model", "radial-tangential"), where),
                        tuple(int(v) for v in data["resolution"]))
    stamps, paths = [], []
    with open(table, newline="") as handle:
        for lineno, row in enumerate(csv.reader(handle), start=1):
            if not row or row[0].lstrip().startswith("#"):
                continue
            try:
                stamps.append(int(row[0]))
            except ValueError:
                raise InputError(f"{folder.name}/data.csv:{lineno}: expected 'timestamp_ns,filename', found "
                                 f"{','.join(row)[:60]!r}") from None
            paths.append(folder / "data" / row[1].strip())
    order = np.argsort(stamps, kind="stable")
    return model, T_BS, [stamps[k] for k in order], [paths[k] for k in order]


def _interpolated_poses(table: Path, stamps_ns: list[int]) -> np.ndarray | None:
    """Body poses ``T_WB`` (N, 4, 4) at ``stamps_ns`` from EuRoC's ground-truth csv (position linear, rotation
    slerp); None with a warning when the ground truth does not cover every frame."""
    from scipy.spatial.transform import Rotation, Slerp

    rows = np.loadtxt(table, delimiter=",", comments="#", ndmin=2)
    times, positions = rows[:, 0], rows[:, 1:4]
    quaternions = rows[:, [5, 6, 7, 4]]  # the csv's w, x, y, z as scipy's x, y, z, w
    wanted = np.asarray(stamps_ns, dtype=np.float64)
    if len(times) < 2 or wanted[0] < times[0] or wanted[-1] > times[-1]:
        log.warning("%s covers %.3f..%.3f s, the frames %.3f..%.3f s: running without ground truth", table,
                    times[0] / 1e9, times[-1] / 1e9, wanted[0] / 1e9, wanted[-1] / 1e9)
        return None
    poses = np.tile(np.eye(4), (len(wanted), 1, 1))
    poses[:, :3, :3] = Slerp(times, Rotation.from_quat(quaternions))(wanted).as_matrix()
    poses[:, :3, 3] = np.stack([np.interp(wanted, times, positions[:, k]) for k in range(3)], axis=1)
    return poses


def open_euroc(path: str | Path, ground_truth: bool = True, confine_to: str | Path | None = None,
               max_pixels: int | None = None) -> FrameSequence:
    """The stereo sequence of the EuRoC folder ``path`` (the folder holding ``mav0``, or ``mav0``)."""
    path = Path(path)
    inside = None if confine_to is None else Path(confine_to).resolve()
    mav0 = path if path.name == "mav0" and not (path / "mav0").is_dir() else path / "mav0"
    for name in ("cam0", "cam1"):
        if not confined(mav0 / name, inside).is_dir():
            raise InputError(f"{path} is no EuRoC folder: it has no mav0/{name} (expected mav0/cam0 and mav0/cam1)")
    left, T_B0, left_ns, left_paths = _camera(mav0 / "cam0", inside)
    right, T_B1, right_ns, right_paths = _camera(mav0 / "cam1", inside)
    pairing = checked_pairing(left_ns, right_ns, "mav0/cam0", "mav0/cam1")
    T_10 = np.linalg.inv(T_B1) @ T_B0  # cam0's frame to cam1's
    calib = StereoCalibration(left, right, T_10[:3, :3], T_10[:3, 3], source="mav0/cam0,cam1 sensor.yaml")
    rect = rectification(calib, left.size)
    store = FileStore([confined(left_paths[i], inside) for i, _ in pairing.pairs],
                      [confined(right_paths[j], inside) for _, j in pairing.pairs], inside, max_pixels)
    stamps = [left_ns[i] for i, _ in pairing.pairs]
    gt = None
    table = mav0 / "state_groundtruth_estimate0" / "data.csv"
    if ground_truth and confined(table, inside).is_file():
        body = _interpolated_poses(table, stamps)
        if body is not None:
            to_rectified = np.eye(4)
            to_rectified[:3, :3] = rect.left_rotation.T  # a rectified-frame point in cam0's frame
            gt = body @ T_B0 @ to_rectified
    count = len(stamps)
    return FrameSequence(path, path.name, store, list(range(count)), list(range(count)), rect,
                         timestamps=[s / 1e9 for s in stamps], gt_poses=gt,
                         meta={"input": "euroc", "rectification": rect.how,
                               "unpaired": {"left": len(pairing.left_only), "right": len(pairing.right_only)},
                               "warnings": unpaired_warning(pairing)})
