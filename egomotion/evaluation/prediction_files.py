"""Loading predictions, ground truth and masks for the ``eval`` commands and the report.

A *source* is a file or a folder. A folder is matched image by image with the ground truth's folder
by file stem (``000000_10``), whatever the extensions. File formats:

- flow: KITTI flow PNG (16-bit, 3 channels), Middlebury ``.flo``, ``.npy`` (HxWx2 float);
- disparity / depth maps: KITTI disparity PNG (16-bit grey), ``.npy`` (HxW, or NxHxW: N images),
  ``.npz`` (``depth_NNN`` keys as :func:`egomotion.data.eigen.write_gt_depths` writes, monodepth2's
  ``data``, or a single array such as Middlebury's ``arr_0``); non-finite values and values <= 0 are
  "no value";
- masks (inliers): 8-bit PNG (non-zero = inlier), ``.npy`` (bool / 0-1) or ``.npz`` (several, by name).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from ..data.flo import read_flo
from ..data.kitti_png import read_disparity_png, read_flow_png

FLOW_EXTS = (".png", ".flo", ".npy")
MAP_EXTS = (".png", ".npy", ".npz")
MASK_EXTS = (".png", ".npy")


class InputError(ValueError):
    """A prediction, ground-truth or mask source is missing, of the wrong kind, or does not pair up."""


def read_flow_any(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Flow and validity from a KITTI PNG, ``.flo`` or ``.npy`` (non-finite = invalid)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"flow file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".png":
        return read_flow_png(path)
    if suffix == ".flo":
        return read_flo(path)
    if suffix == ".npy":
        flow = np.load(path, allow_pickle=False).astype(np.float32)
        if flow.ndim != 3 or flow.shape[2] != 2:
            raise InputError(f"{path}: a flow .npy must be HxWx2, got shape {flow.shape}")
        valid = np.all(np.isfinite(flow), axis=2)
        return np.where(valid[..., None], flow, 0).astype(np.float32), valid
    raise InputError(f"{path}: unknown flow format (use .png, .flo or .npy)")


def read_maps(path: str | Path, allow_pickle: bool = False) -> list[np.ndarray]:
    """One or more HxW float maps (disparity or depth) from a file; no value = NaN."""
    from ..data.eigen import EigenSplitError, load_gt_depths

    path = Path(path)
    if not path.is_file():
        raise InputError(f"file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".png":
        values, valid = read_disparity_png(path)
        maps = [np.where(valid, values, np.nan)]
    elif suffix == ".npy":
        arr = np.load(path, allow_pickle=False).astype(np.float64)
        if arr.ndim not in (2, 3):
            raise InputError(f"{path}: expected HxW or NxHxW, got shape {arr.shape}")
        maps = [arr] if arr.ndim == 2 else list(arr)
    elif suffix == ".npz":
        with np.load(path, allow_pickle=False) as archive:
            names = sorted(archive.files)
        if "data" in names:  # monodepth2's gt_depths.npz (may need pickle)
            try:
                maps = [m.astype(np.float64) for m in load_gt_depths(path, allow_pickle=allow_pickle)]
            except EigenSplitError as exc:
                raise InputError(str(exc)) from None
        else:  # one array (Middlebury's arr_0) or one per image (depth_000, depth_001, ...), by name
            maps = []
            with np.load(path, allow_pickle=False) as archive:
                for name in names:
                    arr = archive[name].astype(np.float64)
                    maps.extend([arr] if arr.ndim == 2 else list(arr))
    else:
        raise InputError(f"{path}: unknown map format (use .png, .npy or .npz)")
    out = []
    for m in maps:
        m = np.asarray(m, dtype=np.float64)
        if m.ndim != 2:
            raise InputError(f"{path}: every map must be HxW, got shape {m.shape}")
        with np.errstate(invalid="ignore"):
            out.append(np.where(np.isfinite(m) & (m > 0), m, np.nan))
    return out


def read_masks(path: str | Path) -> list[np.ndarray]:
    """One or more bool masks: a PNG, an ``.npy`` (HxW or NxHxW) or an ``.npz`` (one array per image, by name)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mask file not found: {path}")
    if path.suffix.lower() == ".npz":
        with np.load(path, allow_pickle=False) as archive:
            return [np.asarray(archive[k]) != 0 for k in sorted(archive.files)]
    if path.suffix.lower() == ".npy":
        arr = np.load(path, allow_pickle=False)
        if arr.ndim == 3:
            return [m != 0 for m in arr]
    return [read_mask(path)]


def read_mask(path: str | Path) -> np.ndarray:
    """A bool HxW mask from a PNG (non-zero = True) or ``.npy``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mask file not found: {path}")
    if path.suffix.lower() == ".npy":
        mask = np.load(path, allow_pickle=False)
    else:
        mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if mask is None:
            raise InputError(f"unreadable mask image: {path}")
    mask = np.asarray(mask)
    if mask.ndim == 3:
        mask = mask.max(axis=2)
    if mask.ndim != 2:
        raise InputError(f"{path}: a mask must be HxW, got shape {mask.shape}")
    return mask != 0


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    """Write a bool mask as an 8-bit PNG (255 = True)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.asarray(mask, dtype=bool).astype(np.uint8) * 255):
        raise InputError(f"could not write {path}")


def _files(folder: Path, exts: tuple[str, ...]) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.is_file() and path.suffix.lower() in exts:
            if path.stem in out:
                raise InputError(f"{folder}: two files for {path.stem!r} ({out[path.stem].name}, {path.name})")
            out[path.stem] = path
    return out


def pair_sources(gt: str | Path, others: dict[str, str | Path | None], gt_exts: tuple[str, ...],
                 other_exts: dict[str, tuple[str, ...]]) -> Iterator[tuple[str, Path, dict[str, Path]]]:
    """Yield ``(name, gt_file, {key: file})`` for a file ground truth or every file of a GT folder.

    Every source in ``others`` must be of the same kind (file or folder) as ``gt``; in folders, each GT
    stem must have one file of the same stem in every other folder.
    """
    gt = Path(gt)
    if not gt.exists():
        raise InputError(f"ground truth not found: {gt}")
    named = {k: Path(v) for k, v in others.items() if v is not None}
    for key, source in named.items():
        if not source.exists():
            raise InputError(f"{key} not found: {source}")
        if source.is_dir() != gt.is_dir():
            raise InputError(f"{key} {source} and ground truth {gt} must both be files or both folders")
    if gt.is_file():
        yield gt.stem, gt, named
        return
    gt_files = _files(gt, gt_exts)
    if not gt_files:
        raise InputError(f"{gt}: no ground-truth files ({', '.join(gt_exts)})")
    listings = {k: _files(v, other_exts[k]) for k, v in named.items()}
    for stem, gt_file in gt_files.items():
        files = {}
        for key, listing in listings.items():
            if stem not in listing:
                raise InputError(f"{named[key]}: no {key} file for ground truth {gt_file.name}")
            files[key] = listing[stem]
        yield stem, gt_file, files
