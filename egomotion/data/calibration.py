"""Stereo calibration files in the formats people have, read into one :class:`StereoCalibration`.

* OpenCV's stereo calibration output (``cv2.FileStorage`` YAML or XML): ``M1`` or ``K1``, ``D1``, ``M2`` or
  ``K2``, ``D2``, ``R``, ``T``, and ``R1 R2 P1 P2`` where ``stereoRectify`` was saved too (optional
  ``image_width``/``image_height`` or ``size``, optional ``distortion_model: equidistant`` for ``cv2.fisheye``);
* a pair of ROS ``camera_info`` YAML files (``camera_calibration``'s output: left first, then right);
* Kalibr's camchain YAML (``cam0``, ``cam1`` with ``T_cn_cnm1``; ``pinhole-radtan`` or ``pinhole-equi``);
* KITTI's ``calib.txt`` (rectified already: ``P0``/``P1``, else ``P2``/``P3``).

Conventions (all of these formats share them): pixel ``(0, 0)`` is the centre of the top-left pixel; ``R``, ``T``
map a point from the left camera's frame to the right's (``x_r = R x_l + T``, so ``T[0]`` is minus the baseline);
``R1``/``R2`` (camera_info's ``R``) rotate each raw camera into the common rectified frame; ``P2[0, 3]`` is
``-fx * baseline``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import read_kitti_calib
from .base import InputError

RADTAN, EQUIDISTANT = "radtan", "equidistant"
_MODELS = {"plumb_bob": RADTAN, "rational_polynomial": RADTAN, "radtan": RADTAN, "radial-tangential": RADTAN,
           "pinhole": RADTAN, "equidistant": EQUIDISTANT, "equi": EQUIDISTANT, "fisheye": EQUIDISTANT,
           "kannala_brandt": EQUIDISTANT}


class CalibrationFileError(InputError):
    """A calibration file is unreadable, of no known format, or lacks a value the rectification needs."""


@dataclass(frozen=True)
class CameraModel:
    """One camera of a stereo pair: raw intrinsics ``K`` (3x3), distortion ``D`` of ``model`` (``radtan``:
    OpenCV's k1 k2 p1 p2 [k3 ...]; ``equidistant``: k1..k4), the image ``size`` (width, height; None where the file
    does not say), and where given the rectification rotation ``R`` and rectified projection ``P`` (3x4)."""

    K: np.ndarray
    D: np.ndarray
    model: str = RADTAN
    size: tuple[int, int] | None = None
    R: np.ndarray | None = None
    P: np.ndarray | None = None


@dataclass(frozen=True)
class StereoCalibration:
    """A stereo pair's calibration: ``left``, ``right``, and the extrinsics ``R``, ``T`` (left camera to right:
    ``x_r = R x_l + T``, metres) where the file gives them; ``source`` names the file(s) for messages."""

    left: CameraModel
    right: CameraModel
    R: np.ndarray | None = None
    T: np.ndarray | None = None
    source: str = "calibration"


def distortion_model(name: str, where: str) -> str:
    """``radtan`` or ``equidistant`` for a distortion model's name in any of the formats."""
    model = _MODELS.get(str(name).strip().lower())
    if model is None:
        raise CalibrationFileError(f"{where}: distortion model {name!r} is not supported (expected one of "
                                   f"{', '.join(sorted(_MODELS))})")
    return model


def matrix(values, shape: tuple[int, ...], what: str, where: str) -> np.ndarray:
    """``values`` as a float64 array of ``shape``, or an error naming ``what`` and ``where``."""
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{where}: {what} is not numeric") from None
    if array.size != int(np.prod(shape)):
        raise CalibrationFileError(f"{where}: {what} has {array.size} numbers, expected {int(np.prod(shape))}")
    if not np.all(np.isfinite(array)):
        raise CalibrationFileError(f"{where}: {what} has NaN or inf")
    return array.reshape(shape)


def read_calibration(paths: list[str | Path]) -> StereoCalibration:
    """The calibration in ``paths``: one file (OpenCV FileStorage, Kalibr camchain, KITTI calib.txt) or two ROS
    camera_info YAML files (left, right). ``CalibrationFileError`` names the file, what was expected and found."""
    files = [Path(p) for p in paths]
    for path in files:
        if not path.is_file():
            raise CalibrationFileError(f"calibration file not found: {path}")
    if len(files) == 2:
        return StereoCalibration(camera_info_yaml(files[0]), camera_info_yaml(files[1]),
                                 source=f"{files[0].name} + {files[1].name}")
    if len(files) != 1:
        raise CalibrationFileError(f"--calib takes one stereo calibration file or two camera_info files (left, "
                                   f"right), got {len(files)}")
    path = files[0]
    text = path.read_text(errors="replace")
    head = text.lstrip()[:200]
    if head.startswith("%YAML") or "opencv-matrix" in text or head.startswith("<?xml") or "<opencv_storage>" in head:
        return opencv_stereo(path)
    if path.suffix.lower() == ".txt" or head[:3] in ("P0:", "P1:", "P2:", "P_r", "cal"):
        return kitti_calib(path)
    data = _yaml(path, text)
    if isinstance(data, dict) and "cam0" in data:
        return kalibr_camchain(path, data)
    if isinstance(data, dict) and "camera_matrix" in data:
        raise CalibrationFileError(f"{path} is one camera_info file: give the left's and the right's "
                                   f"(--calib left.yaml --calib right.yaml)")
    found = sorted(data)[:8] if isinstance(data, dict) else type(data).__name__
    raise CalibrationFileError(
        f"{path}: not a calibration format this reader knows (expected OpenCV FileStorage with K1 D1 K2 D2 R T, "
        f"a Kalibr camchain with cam0/cam1, two ROS camera_info files, or KITTI calib.txt; found keys {found})")


def _yaml(path: Path, text: str):
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CalibrationFileError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None


def opencv_stereo(path: Path) -> StereoCalibration:
    """OpenCV's stereo calibration output (FileStorage YAML or XML)."""
    import cv2

    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise CalibrationFileError(f"{path}: not readable as OpenCV FileStorage ({exc.msg.strip()})") from None
    try:
        def get(*names: str) -> np.ndarray | None:
            for name in names:
                node = storage.getNode(name)
                if node.empty():
                    continue
                value = node.mat()
                if value is None and node.isSeq():  # a plain list of numbers
                    value = np.array([node.at(i).real() for i in range(node.size())])
                if value is not None:
                    return np.asarray(value, dtype=np.float64)
            return None

        def text(name: str) -> str | None:
            node = storage.getNode(name)
            return None if node.empty() or not node.isString() else node.string()

        found = {name: get(*names) for name, names in (("K1", ("K1", "M1")), ("D1", ("D1",)), ("K2", ("K2", "M2")),
                                                       ("D2", ("D2",)), ("R", ("R",)), ("T", ("T",)),
                                                       ("R1", ("R1",)), ("R2", ("R2",)), ("P1", ("P1",)),
                                                       ("P2", ("P2",)))}
        size = None
        width, height = storage.getNode("image_width"), storage.getNode("image_height")
        if not width.empty() and not height.empty():
            size = (int(width.real()), int(height.real()))
        else:
            pair = get("size", "imageSize", "image_size")
            if pair is not None and pair.size == 2:
                size = (int(pair.reshape(-1)[0]), int(pair.reshape(-1)[1]))
        model = text("distortion_model")
    finally:
        storage.release()
    have = [k for k, v in found.items() if v is not None]
    needed = ["K1", "D1", "K2", "D2"]
    rectified = all(found[k] is not None for k in ("R1", "R2", "P1", "P2"))
    if not rectified:
        needed += ["R", "T"]
    missing = [k for k in needed if found[k] is None]
    if missing:
        raise CalibrationFileError(f"{path.name} has {', '.join(have) or 'none of K1 D1 K2 D2 R T'} but no "
                                   f"{', '.join(missing)} (OpenCV stereo calibration: M1|K1 D1 M2|K2 D2 R T, "
                                   f"R1 R2 P1 P2 optional)")
    where = path.name
    kind = distortion_model(model, where) if model else RADTAN

    def camera(k: str, d: str, r: str, p: str) -> CameraModel:
        return CameraModel(matrix(found[k], (3, 3), k, where), found[d].reshape(-1), kind, size,
                           None if not rectified else matrix(found[r], (3, 3), r, where),
                           None if not rectified else matrix(found[p], (3, 4), p, where))

    return StereoCalibration(
        camera("K1", "D1", "R1", "P1"), camera("K2", "D2", "R2", "P2"),
        None if found["R"] is None else matrix(found["R"], (3, 3), "R", where),
        None if found["T"] is None else matrix(found["T"], (3,), "T", where), source=where)


def camera_info_yaml(path: Path) -> CameraModel:
    """One ROS camera_info YAML file (``camera_calibration``'s output, or a CameraInfo message dumped as YAML)."""
    data = _yaml(path, path.read_text(errors="replace"))
    if not isinstance(data, dict):
        raise CalibrationFileError(f"{path}: expected a camera_info YAML mapping, found {type(data).__name__}")
    return camera_info(data, path.name)


def camera_info(data: dict, where: str) -> CameraModel:
    """A camera_info as a mapping: ``camera_matrix``/``distortion_coefficients``/``rectification_matrix``/
    ``projection_matrix`` ({data: [...]}) as ``camera_calibration`` writes, or the message's ``k d r p`` (any case)."""
    def values(*names: str):
        for name in names:
            for key in (name, name.upper()):
                if key in data:
                    value = data[key]
                    return value.get("data") if isinstance(value, dict) else value
        return None

    K, D = values("camera_matrix", "k"), values("distortion_coefficients", "d")
    R, P = values("rectification_matrix", "r"), values("projection_matrix", "p")
    missing = [name for name, value in (("camera_matrix (K)", K), ("projection_matrix (P)", P)) if value is None]
    if missing:
        raise CalibrationFileError(f"{where}: camera_info without {', '.join(missing)} (found keys "
                                   f"{', '.join(sorted(map(str, data))[:10])})")
    width, height = data.get("image_width", data.get("width")), data.get("image_height", data.get("height"))
    size = (int(width), int(height)) if width and height else None
    model = distortion_model(data.get("distortion_model") or "plumb_bob", where)
    return CameraModel(matrix(K, (3, 3), "camera_matrix", where), np.asarray(D or [], dtype=np.float64).reshape(-1),
                       model, size, np.eye(3) if not R else matrix(R, (3, 3), "rectification_matrix", where),
                       matrix(P, (3, 4), "projection_matrix", where))


def kalibr_camchain(path: Path, data: dict) -> StereoCalibration:
    """Kalibr's camchain YAML: ``cam0`` (left) and ``cam1`` (right, ``T_cn_cnm1`` mapping cam0's frame to its own)."""
    where = path.name
    if "cam1" not in data:
        raise CalibrationFileError(f"{where}: Kalibr camchain with cam0 but no cam1 (a stereo pair needs both)")

    def camera(name: str) -> CameraModel:
        cam = data[name]
        missing = [k for k in ("intrinsics", "distortion_coeffs", "resolution") if k not in cam]
        if missing:
            raise CalibrationFileError(f"{where}: {name} has no {', '.join(missing)}")
        if str(cam.get("camera_model", "pinhole")).lower() != "pinhole":
            raise CalibrationFileError(f"{where}: {name}'s camera_model {cam.get('camera_model')!r} is not supported "
                                       f"(expected pinhole, with radtan or equidistant distortion)")
        fx, fy, cx, cy = matrix(cam["intrinsics"], (4,), f"{name} intrinsics", where)
        w, h = cam["resolution"]
        return CameraModel(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]),
                           np.asarray(cam["distortion_coeffs"], dtype=np.float64).reshape(-1),
                           distortion_model(cam.get("distortion_model", "radtan"), f"{where} {name}"), (int(w), int(h)))

    if "T_cn_cnm1" not in data["cam1"]:
        raise CalibrationFileError(f"{where}: cam1 has no T_cn_cnm1 (its pose relative to cam0)")
    extrinsic = matrix(data["cam1"]["T_cn_cnm1"], (4, 4), "cam1 T_cn_cnm1", where)
    return StereoCalibration(camera("cam0"), camera("cam1"), extrinsic[:3, :3], extrinsic[:3, 3], source=where)


def kitti_calib(path: Path) -> StereoCalibration:
    """KITTI's ``calib.txt``: rectified projections ``P0``/``P1`` (grey), else ``P2``/``P3`` (colour)."""
    rows = read_kitti_calib(path)
    pair = next(((a, b) for a, b in (("P0", "P1"), ("P2", "P3")) if a in rows and b in rows), None)
    if pair is None:
        raise CalibrationFileError(f"{path.name}: KITTI calib.txt without P0 and P1 (or P2 and P3) rows (found "
                                   f"{', '.join(sorted(rows)) or 'none'})")
    return StereoCalibration(rectified_camera(rows[pair[0]]), rectified_camera(rows[pair[1]]), source=path.name)


def rectified_camera(P: np.ndarray, size: tuple[int, int] | None = None) -> CameraModel:
    """A camera whose images are rectified already: its projection ``P``, no distortion, no rotation."""
    P = np.asarray(P, dtype=np.float64).reshape(3, 4)
    return CameraModel(P[:, :3].copy(), np.zeros(5), RADTAN, size, np.eye(3), P)
