"""Training data sources: rectified stereo sequences in the KITTI odometry or KITTI raw layout, or any other input
of :func:`egomotion.data.inputs.open_input` (a ROS bag, a EuRoC folder, a stereo folder with its calibration in it).

* odometry: ``ROOT/sequences/SS/image_0,image_1`` (or ``image_2,image_3``) + ``calib.txt``, read through
  :func:`egomotion.data.kitti.open_kitti_sequence`;
* raw: ``ROOT/DATE/DATE_drive_NNNN_sync/image_02/data/*.png`` (+ ``image_03``; ``image_00/01`` grey) with
  ``ROOT/DATE/calib_cam_to_cam.txt`` (``P_rect_02``/``P_rect_03``, or ``P_rect_00``/``P_rect_01``).

A source is a list of frames (left path, right path, frame number; a :class:`FrameKey` for an input whose frames
are no files of their own, read through its sequence, rectified) and its camera at native size. A source may be
played mirrored (:func:`mirrored_source`: the images flipped left-right and the cameras swapped, a rectified pair
of the mirrored world, as the wide protocol's mirrored conditions) or be a rendered synthetic street with exact
labels (:mod:`egomotion.train.synthetic_sources`). Every frame is
read through :meth:`StereoSource.read`: with ``confine_to`` (the service's adaptation jobs) each file is checked to
lie inside that folder as it is opened, as :func:`egomotion.data.kitti.confined` does for the estimation.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..data.kitti import DatasetError, confined, open_kitti_sequence

_DATE = re.compile(r"^\d{4}_\d{2}_\d{2}$")
_RAW_CAMERAS = {"color": ("image_02", "image_03", "P_rect_02", "P_rect_03"),
                "gray": ("image_00", "image_01", "P_rect_00", "P_rect_01")}
PAPER_POSE_SEQUENCES = [f"{i:02d}" for i in range(9)]  # the paper's pose models: odometry 00-08


@dataclass(frozen=True)
class FrameKey:
    """One image of an input read through its sequence (a bag's message, a raw image rectified on reading)."""

    input: str
    position: int
    right: bool

    def __str__(self) -> str:  # the dataset's cache key
        return f"{self.input}#{self.position}{'R' if self.right else 'L'}"


@dataclass
class StereoSource:
    """One rectified stereo sequence available for training."""

    name: str  # odometry "00"; raw "2011_09_26_drive_0001_sync"
    layout: str  # "odometry" or "raw"
    left: list[Path]
    right: list[Path]
    frames: list[int]  # frame numbers (file indices), aligned with left/right
    camera: Camera  # at the images' native size
    stereo: bool = True  # False: a left-only sequence for the flow network (``right`` repeats ``left``)
    confine_to: Path | None = None  # resolved folder every frame must lie in when it is read (None: no check)
    max_pixels: int | None = None  # frames declaring more pixels are refused before decoding (None: no bound)
    frames_from: object | None = None  # the FrameSequence that reads FrameKey frames (None: frames are files)
    mirrored: bool = False  # every image read is flipped left-right (``left`` / ``right`` are already swapped)
    exact_labels: object | None = None  # a synthetic street's exact flow and disparity (``labels(i0, i1)``)
    max_gap: int | None = None  # this source's own bound on a pair's frame gap (None: the run's)
    both_directions: bool = True  # False: only t0 < t1 pairs (exact labels exist only forwards)

    def __len__(self) -> int:
        return len(self.frames)

    def key(self, path: "Path | FrameKey") -> str:
        """The cache key of one of this source's images: its path, told apart from the same file mirrored."""
        return f"{'mirrored:' if self.mirrored else ''}{path}"

    def read(self, path: "Path | FrameKey") -> np.ndarray:
        """Decode one of this source's frames (``egomotion.images.read_image``), checked against ``confine_to``
        at the moment it is opened (``OutsideRootError`` naming the file), so a link swapped in after the source
        was listed is refused too; a :class:`FrameKey` through ``frames_from`` (which checks the same)."""
        from ..images import read_image

        if isinstance(path, FrameKey):
            image = self.frames_from.image(path.position, path.right)
        else:
            image = read_image(confined(path, self.confine_to), self.max_pixels)
        return np.ascontiguousarray(image[:, ::-1]) if self.mirrored else image


def read_through_source(name: str, layout: str, reader: object, count: int, camera: Camera,
                        frames: list[int] | None = None, key: str | None = None, **fields) -> StereoSource:
    """A source of ``count`` stereo frames that are no files of their own, each image read through ``reader``
    (``reader.image(position, right)``: a bag's sequence, a stream's ring, a rendered street) by its position;
    ``frames``: their frame numbers (default ``0 .. count - 1``), ``key``: the :class:`FrameKey` input that tells
    their images apart in the caches (default ``name``); ``fields``: other :class:`StereoSource` fields."""
    key = name if key is None else key
    return StereoSource(name, layout, [FrameKey(key, k, False) for k in range(count)],
                        [FrameKey(key, k, True) for k in range(count)],
                        list(range(count)) if frames is None else list(frames), camera, frames_from=reader, **fields)


def mirrored_source(source: StereoSource) -> StereoSource:
    """``source`` played mirrored: each new left image is the old right one flipped left-right (and the new right
    the old left), the camera's principal point mirrored (:func:`egomotion.data.conditions.mirror_camera`): a
    rectified stereo sequence of the mirrored world, where a left turn is a right turn. Pseudo-labels computed on
    it are the classical front end's on those images, so they are as exact as the original's."""
    from dataclasses import replace

    from ..data.conditions import mirror_camera

    if source.mirrored or not source.stereo:
        raise ValueError(f"{source.name}: only an unmirrored stereo source can be mirrored")
    return replace(source, name=f"{source.name} mirrored", left=list(source.right), right=list(source.left),
                   camera=mirror_camera(source.camera), mirrored=True)


def detect_layout(root: Path) -> str:
    """``"odometry"`` (has ``sequences/``) or ``"raw"`` (has ``YYYY_MM_DD/`` date folders)."""
    if (root / "sequences").is_dir():
        return "odometry"
    if root.is_dir() and any(p.is_dir() and _DATE.match(p.name) for p in root.iterdir()):
        return "raw"
    raise DatasetError(f"{root}: neither a KITTI odometry root (sequences/) nor a KITTI raw root (YYYY_MM_DD/)")


def _odometry_sources(root: Path, sequences: list[str] | None, cameras: str, confine_to: Path | None = None,
                      max_pixels: int | None = None) -> list[StereoSource]:
    available = sorted(p.name for p in (root / "sequences").iterdir() if p.is_dir())
    wanted = available if sequences is None else [s for s in sequences if s in available]
    sources = []
    for name in wanted:
        seq_dir = root / "sequences" / name
        has_right = (seq_dir / "image_1").is_dir() or (seq_dir / "image_3").is_dir()
        if not has_right:
            if sequences is not None:
                raise DatasetError(f"{seq_dir}: no right images (image_1 or image_3); stereo training needs both")
            continue  # a monocular extract when scanning everything: not usable, skip it
        seq = open_kitti_sequence(root, name, cameras, ground_truth=False,  # no labels in training, ever
                                  confine_to=confine_to, max_pixels=max_pixels)
        sources.append(StereoSource(name, "odometry", list(seq.left_paths), list(seq.right_paths),
                                    list(seq.frame_indices), seq.camera, confine_to=seq.confine_to,
                                    max_pixels=max_pixels))
    return sources


def _raw_frames(folder: Path) -> dict[int, Path]:
    data = folder / "data"
    if not data.is_dir():
        return {}
    return {int(p.stem): p for p in data.iterdir() if p.suffix.lower() == ".png" and p.stem.isdigit()}


def _raw_sources(root: Path, sequences: list[str] | None, cameras: str) -> list[StereoSource]:
    from ..images import read_image

    kind = "color" if cameras in ("auto", "color") else "gray"
    left_name, right_name, p_left, p_right = _RAW_CAMERAS[kind]
    sources = []
    for date in sorted(p for p in root.iterdir() if p.is_dir() and _DATE.match(p.name)):
        calib = date / "calib_cam_to_cam.txt"
        for drive in sorted(p for p in date.iterdir() if p.is_dir() and "_drive_" in p.name):
            if sequences is not None and drive.name not in sequences:
                continue
            left, right = _raw_frames(drive / left_name), _raw_frames(drive / right_name)
            common = sorted(set(left) & set(right))
            if len(common) < 2:
                continue
            if not calib.is_file():
                raise DatasetError(f"{calib} not found (needed for {drive.name})")
            first = read_image(left[common[0]])
            camera = Camera.from_kitti_calib(calib, first.shape[1], first.shape[0], p_left, p_right)
            sources.append(StereoSource(drive.name, "raw", [left[i] for i in common], [right[i] for i in common],
                                        common, camera))
    return sources


def _input_source(root: Path, confine_to: Path | None, max_pixels: int | None) -> StereoSource:
    """The one source of a bag, EuRoC folder or stereo folder (its own name), never its ground truth."""
    from ..data.inputs import open_input

    sequence = open_input(root, ground_truth=False, confine_to=confine_to, max_pixels=max_pixels)
    return read_through_source(sequence.sequence, sequence.meta.get("input", "input"), sequence, len(sequence),
                               sequence.camera, frames=list(sequence.frame_indices), key=str(root),
                               confine_to=confine_to, max_pixels=max_pixels)


def find_flow_sources(roots: list[str | Path], sequences: list[str]) -> list[StereoSource]:
    """Left-only KITTI odometry sequences (``ROOT/sequences/SS/image_0`` or ``image_2`` + ``calib.txt``) for the
    flow network's teacher phase: monocular extracts add temporal pairs where no right image exists. The sources
    are marked ``stereo=False`` and their ``right`` list repeats ``left`` (the disparity network gets no label
    from them). ``DatasetError`` when a named sequence is under no root."""
    from ..data.kitti import _list_frames
    from ..images import read_image

    sources = []
    for name in sequences:
        for root in (Path(r) for r in roots):
            seq_dir = root / "sequences" / name
            folder = next((seq_dir / f for f in ("image_0", "image_2") if (seq_dir / f).is_dir()), None)
            if folder is None or not (seq_dir / "calib.txt").is_file():
                continue
            frames = sorted(_list_frames(folder).items())
            if len(frames) < 2:
                raise DatasetError(f"{folder}: fewer than two frames")
            first = read_image(frames[0][1])
            rows = ("P0", "P1") if folder.name == "image_0" else ("P2", "P3")
            camera = Camera.from_kitti_calib(seq_dir / "calib.txt", first.shape[1], first.shape[0], *rows)
            paths = [p for _, p in frames]
            sources.append(StereoSource(name, "odometry", paths, list(paths), [i for i, _ in frames], camera,
                                        stereo=False))
            break
        else:
            raise DatasetError(f"flow sequence {name} not found (sequences/{name}/image_0 or image_2 with calib.txt) "
                               f"under {', '.join(str(r) for r in roots)}")
    return sources


def find_sources(roots: list[str | Path], sequences: list[str] | None = None, cameras: str = "auto",
                 confine_to: str | Path | None = None, max_pixels: int | None = None) -> list[StereoSource]:
    """All stereo sequences under ``roots`` (each odometry or raw, or one bag, EuRoC or stereo folder named by its
    folder or file name), optionally only the named ones.

    ``confine_to``: every file read, now and later (:meth:`StereoSource.read`), must lie inside this folder
    (odometry layout only: the service's layout; a raw root is refused with it). ``max_pixels``: the frames'
    size bound, as for :func:`egomotion.data.kitti.open_kitti_sequence`.

    Raises ``DatasetError`` when a named sequence is found under no root or nothing usable is found.
    """
    sources: list[StereoSource] = []
    for root in roots:
        root = Path(root)
        from ..data.inputs import input_kind

        if input_kind(root) in ("bag", "euroc", "stereo-folder"):
            found = [_input_source(root, None if confine_to is None else Path(confine_to).resolve(), max_pixels)]
            sources.extend(s for s in found if sequences is None or s.name in sequences)
            continue
        if not root.is_dir():
            raise DatasetError(f"data root not found: {root}")
        layout = detect_layout(root)
        if layout == "odometry":
            found = _odometry_sources(root, sequences, cameras, confine_to, max_pixels)
        elif confine_to is not None or max_pixels is not None:
            raise DatasetError(f"{root}: a KITTI raw root cannot be read confined (only the odometry layout)")
        else:
            found = _raw_sources(root, sequences, cameras)
        sources.extend(found)
    if sequences is not None:
        missing = sorted(set(sequences) - {s.name for s in sources})
        if missing:
            raise DatasetError(f"sequences not found under {', '.join(str(r) for r in roots)}: {', '.join(missing)}")
    if not sources:
        raise DatasetError(f"no stereo sequences found under {', '.join(str(r) for r in roots)}")
    return sources
