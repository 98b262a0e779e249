"""A calibrated stereo folder: ``left/`` and ``right/`` (or ``cam0/``, ``cam1/``) image files and a calibration
file (``--calib``, else the one calibration file found in the folder; formats in
:mod:`egomotion.data.calibration`).

Files pair up by name where both folders hold the same names, else by the timestamps in their names (a number of
10 or more digits: seconds, ms, us or ns by its length, or a decimal number of seconds), else in natural sort
order when both hold as many. Optional beside them: ``times.txt`` (one timestamp in seconds a frame) and
``poses.txt`` (KITTI rows of the left rectified camera, one a frame) for the metrics.
"""
from __future__ import annotations

import re
from pathlib import Path

from .base import InputError
from .calibration import read_calibration
from .frames import FileStore, FrameSequence
from .kitti import confined
from .pairing import checked_pairing, unpaired_warning
from .rectify import rectification

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff"}
FOLDER_PAIRS = [("left", "right"), ("Left", "Right"), ("cam0", "cam1"), ("image_left", "image_right"), ("L", "R")]
CALIB_NAMES = ("calib*.yaml", "calib*.yml", "calib*.xml", "calib.txt", "*camchain*.yaml", "stereo*.yaml",
               "stereo*.yml", "stereo*.xml", "extrinsics.yml", "camera.yaml")
_STAMP = re.compile(r"(\d{10,}(?:\.\d+)?|\d+\.\d+)")


def stereo_folders(path: Path) -> tuple[Path, Path] | None:
    """The (left, right) image folders of a stereo folder, or None."""
    return next(((path / a, path / b) for a, b in FOLDER_PAIRS if (path / a).is_dir() and (path / b).is_dir()), None)


def natural_key(name: str) -> list:
    """Sort key that orders ``frame_2`` before ``frame_10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def stamp_ns(name: str) -> int | None:
    """The timestamp in a file name, in ns: digits by their count (10: s, 13: ms, 16: us, 19: ns), or decimal
    seconds; None when the name holds no such number."""
    found = _STAMP.findall(Path(name).stem)
    if len(found) != 1:
        return None
    text = found[0]
    if "." in text:
        return round(float(text) * 1e9)
    scale = {10: 1e9, 13: 1e6, 16: 1e3, 19: 1}.get(len(text))
    return None if scale is None else int(text) * int(scale)


def _images(folder: Path, inside: Path | None) -> list[Path]:
    files = [confined(p, inside) for p in confined(folder, inside).iterdir()
             if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")]
    return sorted(files, key=lambda p: natural_key(p.name))


def _calibration_files(path: Path, calib: list[str | Path] | None) -> list[Path]:
    if calib:
        return [Path(c) for c in calib]
    found = sorted({p for pattern in CALIB_NAMES for p in path.glob(pattern)})
    pair = [path / "left.yaml", path / "right.yaml"]
    if not found and all(p.is_file() for p in pair):
        return pair
    if len(found) == 1:
        return found
    raise InputError(f"stereo folder {path} needs its calibration: --calib FILE (OpenCV stereo calibration YAML/XML, "
                     f"Kalibr camchain, KITTI calib.txt) or --calib left.yaml --calib right.yaml (ROS camera_info); "
                     f"{'found several: ' + ', '.join(p.name for p in found) if found else 'found none in the folder'}")


def open_stereo_folder(path: str | Path, calib: list[str | Path] | None = None, confine_to: str | Path | None = None,
                       max_pixels: int | None = None, ground_truth: bool = True) -> FrameSequence:
    """The stereo sequence of the folder ``path`` (see the module doc)."""
    from ..images import read_image
    from ..poses import read_kitti_poses

    path = Path(path)
    inside = None if confine_to is None else Path(confine_to).resolve()
    folders = stereo_folders(path)
    if folders is None:
        raise InputError(f"{path} has no left/ and right/ image folders (expected one of "
                         f"{', '.join(f'{a}/ + {b}/' for a, b in FOLDER_PAIRS)})")
    lefts, rights = _images(folders[0], inside), _images(folders[1], inside)
    if len(lefts) < 2 or len(rights) < 2:
        raise InputError(f"{path}: {len(lefts)} images in {folders[0].name}/ and {len(rights)} in "
                         f"{folders[1].name}/ (expected at least 2 each, {', '.join(sorted(IMAGE_SUFFIXES))})")
    stamps, warnings = None, []
    left_names, right_names = [p.name for p in lefts], [p.name for p in rights]
    if left_names == right_names:
        pairs = [(k, k) for k in range(len(lefts))]
    elif all(stamp_ns(n) is not None for n in left_names + right_names):
        by_stamp_l = sorted(range(len(lefts)), key=lambda k: stamp_ns(left_names[k]))
        by_stamp_r = sorted(range(len(rights)), key=lambda k: stamp_ns(right_names[k]))
        pairing = checked_pairing([stamp_ns(left_names[k]) for k in by_stamp_l],
                                  [stamp_ns(right_names[k]) for k in by_stamp_r],
                                  f"{folders[0].name}/", f"{folders[1].name}/")
        pairs = [(by_stamp_l[i], by_stamp_r[j]) for i, j in pairing.pairs]
        warnings = unpaired_warning(pairing)
        stamps = [stamp_ns(left_names[i]) / 1e9 for i, _ in pairs]
    elif len(lefts) == len(rights):
        pairs = [(k, k) for k in range(len(lefts))]
    else:
        raise InputError(f"{path}: {len(lefts)} images in {folders[0].name}/ and {len(rights)} in "
                         f"{folders[1].name}/ with different names and no timestamps in them: cannot pair them "
                         f"(expected the same names, timestamps in the names, or as many files on each side)")
    times = path / "times.txt"
    if stamps is None and confined(times, inside).is_file():
        values = [float(v) for v in times.read_text().split()]
        if len(values) != len(pairs):
            raise InputError(f"{times.name} has {len(values)} timestamps for {len(pairs)} frames "
                             f"(one a frame expected)")
        stamps = values
    first = read_image(lefts[pairs[0][0]], max_pixels)
    calibration = read_calibration([confined(p, inside) for p in _calibration_files(path, calib)])
    rect = rectification(calibration, (first.shape[1], first.shape[0]))
    gt = None
    pose_file = path / "poses.txt"
    if ground_truth and confined(pose_file, inside).is_file():
        gt = read_kitti_poses(pose_file)
        if len(gt) != len(pairs):
            raise InputError(f"{pose_file.name} has {len(gt)} poses for {len(pairs)} frames (one a frame expected)")
    store = FileStore([lefts[i] for i, _ in pairs], [rights[j] for _, j in pairs], inside, max_pixels)
    count = len(pairs)
    return FrameSequence(path, path.name, store, list(range(count)), list(range(count)), rect, timestamps=stamps,
                         gt_poses=gt, meta={"input": "stereo-folder", "rectification": rect.how,
                                            "calibration": calibration.source, "warnings": warnings})
