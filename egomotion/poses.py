"""KITTI pose files and pose arithmetic (4x4 homogeneous matrices, float64)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import numpy as np


class PoseFileError(ValueError):
    """A pose file is missing or has a malformed row."""


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """Read a KITTI pose file: one 3x4 row-major ``[R|t]`` per line (12 numbers).

    Lines of 13 numbers (a leading frame index, as kitti-odom-eval writes) are accepted too;
    the index is dropped. Returns an ``(N, 4, 4)`` array.
    """
    path = Path(path)
    if not path.is_file():
        raise PoseFileError(f"pose file not found: {path}")
    poses = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            raise PoseFileError(f"{path}:{lineno}: non-numeric value in pose row") from None
        if len(values) == 13:
            values = values[1:]
        if len(values) != 12:
            raise PoseFileError(f"{path}:{lineno}: expected 12 numbers, found {len(values)}")
        pose = np.eye(4)
        pose[:3, :4] = np.asarray(values).reshape(3, 4)
        if not np.all(np.isfinite(pose)):
            raise PoseFileError(f"{path}:{lineno}: pose row has NaN or inf")
        poses.append(pose)
    if not poses:
        raise PoseFileError(f"{path}: no poses")
    return np.stack(poses)


def read_kitti_pose_indices(path: str | Path) -> np.ndarray | None:
    """Frame indices of a 13-column pose file, or ``None`` for a plain 12-column file."""
    first = [line for line in Path(path).read_text().splitlines() if line.strip()]
    if not first or len(first[0].split()) != 13:
        return None
    return np.array([int(float(line.split()[0])) for line in first])


def format_kitti_pose(pose: np.ndarray) -> str:
    """One KITTI pose row (12 numbers, row-major 3x4)."""
    return " ".join(f"{v:.9e}" for v in np.asarray(pose, dtype=np.float64)[:3, :4].reshape(-1))


def write_kitti_poses(path: str | Path, poses: Iterable[np.ndarray]) -> None:
    """Write poses as KITTI rows, one per line."""
    Path(path).write_text("".join(format_kitti_pose(p) + "\n" for p in poses))


def accumulate(relative: Sequence[np.ndarray], start: np.ndarray | None = None) -> np.ndarray:
    """Absolute poses from relative motions ``T(t->t+1)`` (pose of camera t+1 in camera t's frame).

    Returns ``len(relative) + 1`` poses, the first being ``start`` (identity by default).
    """
    current = np.eye(4) if start is None else np.asarray(start, dtype=np.float64)
    out = [current]
    for rel in relative:
        current = current @ np.asarray(rel, dtype=np.float64)
        out.append(current)
    return np.stack(out)


def relative_poses(absolute: np.ndarray) -> np.ndarray:
    """``T(t->t+1) = inv(P_t) @ P_t+1`` for consecutive absolute poses."""
    absolute = np.asarray(absolute, dtype=np.float64)
    return np.stack([np.linalg.inv(a) @ b for a, b in zip(absolute[:-1], absolute[1:])])


def write_tum_poses(path: str | Path, times: Sequence[float], poses: np.ndarray) -> None:
    """Write poses as a TUM trajectory: one ``timestamp tx ty tz qx qy qz qw`` line a pose (seconds to the
    microsecond, metres, the rotation's unit quaternion with w last and w >= 0), what evo, ORB-SLAM3 and the TUM
    tools read."""
    from scipy.spatial.transform import Rotation

    poses = np.asarray(poses, dtype=np.float64)
    if len(times) != len(poses):
        raise ValueError(f"{len(times)} timestamps for {len(poses)} poses")
    quaternions = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    quaternions[quaternions[:, 3] < 0] *= -1
    lines = [f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*pose[:3, 3], *q)) + "\n"
             for t, pose, q in zip(times, poses, quaternions)]
    Path(path).write_text("".join(lines))


def read_tum_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory (``#`` comments allowed): its timestamps ``(N,)`` and poses ``(N, 4, 4)``."""
    from scipy.spatial.transform import Rotation

    path = Path(path)
    if not path.is_file():
        raise PoseFileError(f"pose file not found: {path}")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            raise PoseFileError(f"{path}:{lineno}: non-numeric value in TUM row") from None
        if len(values) != 8:
            raise PoseFileError(f"{path}:{lineno}: expected 8 numbers (t tx ty tz qx qy qz qw), found {len(values)}")
        rows.append(values)
    if not rows:
        raise PoseFileError(f"{path}: no poses")
    table = np.asarray(rows)
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(table[:, 4:8]).as_matrix()
    poses[:, :3, 3] = table[:, 1:4]
    return table[:, 0], poses
