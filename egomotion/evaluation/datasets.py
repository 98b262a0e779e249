"""What evaluations a data ROOT allows: the layouts the report looks for (see ``docs/evaluation.md``).

- odometry: ``ROOT/sequences/SS`` with ``ROOT/poses/SS.txt`` (KITTI odometry layout);
- KITTI 2015 scene flow (flow, stereo depth, inlier quality): a ``training`` folder with ``image_2``,
  ``image_3`` and ``flow_occ`` (+ ``flow_noc``) and/or ``disp_occ_0``, at ``ROOT/training``,
  ``ROOT/data_scene_flow/training``, ``ROOT/kitti2015/training`` or ``ROOT/kitti_2015/training``;
  calibration ``calib_cam_to_cam/NNNNNN.txt`` in that folder or in ``data_scene_flow_calib/training``;
- Eigen depth: KITTI raw drives (``DATE/DATE_drive_NNNN_sync``) under ``ROOT/raw`` or ``ROOT``, with
  the GT depths in ``--eigen-gt``, ``ROOT/eigen/gt_depths.npz``, ``ROOT/raw/gt_depths.npz``, or computed
  from the drives' velodyne scans.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..data.eigen import (
    EIGEN_TEST_FILES,
    RawFrame,
    camera_from_cam_to_cam,
    load_gt_depths,
    read_split_file,
    velodyne_depth_map,
)
from .depth import KITTI_BASELINE_M, KITTI_WIDTH_TO_FOCAL

KITTI2015_CANDIDATES = ("training", "data_scene_flow/training", "kitti2015/training", "kitti_2015/training")


def find_odometry_sequences(root: Path) -> tuple[list[str], str | None]:
    """Sequence names under ``ROOT/sequences`` that have ground truth, or a reason there are none."""
    folder = root / "sequences"
    if not folder.is_dir():
        return [], f"no {folder}"
    names = sorted(p.name for p in folder.iterdir() if p.is_dir())
    with_gt = [n for n in names if (root / "poses" / f"{n}.txt").is_file()]
    if not with_gt:
        return [], f"no ground-truth poses in {root / 'poses'} for the sequences {names}"
    return with_gt, None


@dataclass
class Kitti2015Set:
    """KITTI 2015 scene-flow training data found under ROOT."""

    training: Path
    ids: list[str]
    calib_dir: Path | None
    has_flow: bool
    has_flow_noc: bool
    has_disparity: bool

    def image(self, camera: int, frame_id: str, t: int) -> Path:
        return self.training / f"image_{camera}" / f"{frame_id}_{t}.png"

    def flow_gt(self, frame_id: str, noc: bool = False) -> Path:
        return self.training / ("flow_noc" if noc else "flow_occ") / f"{frame_id}_10.png"

    def disparity_gt(self, frame_id: str) -> Path:
        return self.training / "disp_occ_0" / f"{frame_id}_10.png"

    def camera(self, frame_id: str, width: int, height: int) -> tuple[Camera, str]:
        """The rectified colour stereo camera of one image and where it came from."""
        if self.calib_dir is not None and (self.calib_dir / f"{frame_id}.txt").is_file():
            path = self.calib_dir / f"{frame_id}.txt"
            return camera_from_cam_to_cam(path, width, height), str(path)
        focal = KITTI_WIDTH_TO_FOCAL.get(width)
        if focal is None:
            raise ValueError(f"KITTI 2015 image {frame_id}: no calibration file and no known focal length for "
                             f"width {width}")
        # No calibration: monodepth's focal for this width, the KITTI baseline, the image centre.
        return (Camera(focal, focal, (width - 1) / 2.0, (height - 1) / 2.0, KITTI_BASELINE_M, width, height),
                f"approximate (focal for width {width}, baseline {KITTI_BASELINE_M} m, image centre)")


def find_kitti2015(root: Path) -> tuple[Kitti2015Set | None, str | None]:
    """The KITTI 2015 training folder under ROOT, or why there is none."""
    for rel in KITTI2015_CANDIDATES:
        training = root / rel
        if not (training / "image_2").is_dir() or not (training / "image_3").is_dir():
            continue
        has_flow = (training / "flow_occ").is_dir()
        has_disp = (training / "disp_occ_0").is_dir()
        if not (has_flow or has_disp):
            continue
        ids = sorted(p.name[:-7] for p in (training / "image_2").glob("*_10.png")
                     if (training / "image_2" / f"{p.name[:-7]}_11.png").is_file()
                     and (training / "image_3" / p.name).is_file())
        if not ids:
            return None, f"{training}: no complete image triples (image_2 NNNNNN_10/_11, image_3 NNNNNN_10)"
        calib_dir = None
        for cand in (training / "calib_cam_to_cam", root / "data_scene_flow_calib" / "training" / "calib_cam_to_cam",
                     training.parent.parent / "data_scene_flow_calib" / "training" / "calib_cam_to_cam"):
            if cand.is_dir():
                calib_dir = cand
                break
        return Kitti2015Set(training, ids, calib_dir, has_flow, (training / "flow_noc").is_dir(), has_disp), None
    return None, ("no KITTI 2015 training data (image_2, image_3 and flow_occ or disp_occ_0) under "
                  + ", ".join(str(root / c) for c in KITTI2015_CANDIDATES))


@dataclass
class EigenSet:
    """The Eigen test split on KITTI raw drives found under ROOT."""

    raw_root: Path
    frames: list[RawFrame]
    gt_file: Path | None  # None: GT from the velodyne scans
    allow_pickle: bool = False

    def load_gt(self) -> list[np.ndarray] | None:
        return None if self.gt_file is None else load_gt_depths(self.gt_file, self.allow_pickle)

    def gt_depth(self, index: int, preloaded: list[np.ndarray] | None) -> np.ndarray:
        if preloaded is not None:
            return preloaded[index].astype(np.float64)
        return velodyne_depth_map(self.raw_root, self.frames[index])

    def next_image(self, frame: RawFrame) -> Path:
        """Frame t+1 for the flow network, or t itself at the end of a drive."""
        following = RawFrame(frame.drive, frame.frame + 1, frame.camera).image_path(self.raw_root)
        return following if following.is_file() else frame.image_path(self.raw_root)

    def camera(self, frame: RawFrame, width: int, height: int) -> Camera:
        return camera_from_cam_to_cam(frame.calib_dir(self.raw_root) / "calib_cam_to_cam.txt", width, height)


def find_eigen(root: Path, eigen_gt: Path | None = None, allow_pickle: bool = False,
               limit: int | None = None) -> tuple[EigenSet | None, str | None]:
    """The Eigen split under ROOT, or why it cannot be evaluated. Every one of the 697 images must be
    there, or with ``limit`` (``--max-frames``) the first ``limit`` of them, in split order."""
    frames = read_split_file(EIGEN_TEST_FILES)
    if limit is not None:
        frames = frames[:limit]
    for raw_root in (root / "raw", root):
        if not (raw_root / frames[0].drive).is_dir():
            continue
        missing = [f for f in frames if not f.image_path(raw_root).is_file()
                   or not f.image_path(raw_root, camera=3).is_file()]
        if missing:
            return None, (f"{raw_root}: {len(missing)} of the {len(frames)} Eigen test images are missing "
                          f"(first: {missing[0].image_path(raw_root)})")
        gt_file = eigen_gt
        if gt_file is None:
            for cand in (root / "eigen" / "gt_depths.npz", raw_root / "gt_depths.npz"):
                if cand.is_file():
                    gt_file = cand
                    break
        if gt_file is None:
            no_velo = [f for f in frames if not f.velodyne_path(raw_root).is_file()]
            if no_velo:
                return None, (f"{raw_root}: no Eigen GT depth file and {len(no_velo)} velodyne scans missing "
                              f"(give --eigen-gt gt_depths.npz)")
        elif not Path(gt_file).is_file():
            return None, f"Eigen GT depth file not found: {gt_file}"
        return EigenSet(raw_root, frames, Path(gt_file) if gt_file else None, allow_pickle), None
    return None, f"no KITTI raw drives of the Eigen split under {root / 'raw'} or {root}"
