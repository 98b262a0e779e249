"""ORB-SLAM3 stereo as a benchmark peer (the optional ``baselines`` extra: ``pip install -e .[baselines]``).

ORB-SLAM3 (through the ``pyorbslam3`` wheel) runs a whole KITTI sequence at a processing size: every frame
converted to grey and resized as our pipeline does (``egomotion.images.resize``), the camera scaled with
``Camera.scaled``; settings are upstream's KITTI stereo ones (2000 ORB features, 8 levels, scale 1.2, FAST
20/7, close points within 40 baselines) at both sizes, with two identical ``PinHole`` cameras and the stereo
baseline as their extrinsics (the upstream yamls' ``Rectified`` type crashes this wheel). Frames are fed at the
rate of the drive, as upstream's ``stereo_kitti.cc`` does (after a frame, wait until its interval from
``times.txt`` has passed; 0.1 s where a clip has no ``times.txt``): local mapping runs in its own thread and
would otherwise fall behind on a slow machine. The vocabulary is our own (``orb_vocabulary``).

The trajectory is ORB-SLAM3's own after shutdown (``SaveTrajectoryTUM``: every tracked frame relative to its
optimised reference keyframe), rebased so that the first frame is the identity; a frame it did not track holds
the pose of the one before (counted in ``untracked_frames``).

ORB-SLAM3 is multithreaded and not deterministic, and a C++ crash would take the caller down with it: use
:func:`run_isolated`, which runs ``python -m egomotion.baselines.orbslam3`` in a child process (also the whole
process the speed benchmark times)::

    python -m egomotion.baselines.orbslam3 --data ROOT --sequence 00 --size 448x128 --out DIR [--max-frames N]

writes ``DIR/poses.txt`` (KITTI rows, camera-to-world of the left camera), ``DIR/run.json`` (timings, frames
tracked) and ``DIR/orbslam3.log`` (ORB-SLAM3's own output).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..data.kitti import KittiSequence, open_kitti_sequence
from ..images import normalize_image, resize, to_gray
from ..poses import read_kitti_poses, write_kitti_poses
from .orb_vocabulary import VocabularyError, default_data_root, vocabulary_path

EXTRA_HINT = "pip install -e .[baselines]"
KITTI_FRAME_INTERVAL_S = 0.1  # KITTI's 10 Hz, for a clip without times.txt


class MissingExtraError(ImportError):
    """``pyorbslam3`` (the ``baselines`` extra) is not installed."""


class OrbSlamError(RuntimeError):
    """ORB-SLAM3 failed on a sequence (crashed, tracked nothing, or wrote no trajectory)."""


def require_pyorbslam3():
    """The ``pyorbslam3`` module, or ``MissingExtraError`` saying how to install it."""
    try:
        import pyorbslam3
    except ImportError as error:
        raise MissingExtraError(f"the ORB-SLAM3 peer needs pyorbslam3, the 'baselines' extra: {EXTRA_HINT} "
                                f"({error})") from None
    return pyorbslam3


def available() -> bool:
    """Whether the ``baselines`` extra is installed (the wheel imports)."""
    try:
        require_pyorbslam3()
    except MissingExtraError:
        return False
    return True


@dataclass
class OrbSlamSettings:
    """ORB-SLAM3's stereo settings (upstream's KITTI values; the same at every processing size)."""

    features: int = 2000
    scale_factor: float = 1.2
    pyramid_levels: int = 8
    fast_initial: int = 20
    fast_min: int = 7
    close_depth_baselines: float = 40.0  # Stereo.ThDepth: a point closer than this many baselines is "close"
    fps: float = 10.0


def settings_yaml(camera: Camera, settings: OrbSlamSettings | None = None) -> str:
    """ORB-SLAM3's settings file (format 1.0) for a rectified stereo ``camera`` at its size.

    Two identical pinhole cameras without distortion, the right one ``baseline`` metres along +x of the left
    (``Stereo.T_c1_c2`` is the pose of camera 2 in camera 1)."""
    s = settings or OrbSlamSettings()
    lines = ['%YAML:1.0', '---', 'File.version: "1.0"', 'Camera.type: "PinHole"']
    for cam in ("Camera1", "Camera2"):
        lines += [f"{cam}.fx: {camera.fx:.6f}", f"{cam}.fy: {camera.fy:.6f}", f"{cam}.cx: {camera.cx:.6f}",
                  f"{cam}.cy: {camera.cy:.6f}", f"{cam}.k1: 0.0", f"{cam}.k2: 0.0", f"{cam}.p1: 0.0",
                  f"{cam}.p2: 0.0"]
    extrinsics = np.eye(4)
    extrinsics[0, 3] = camera.baseline
    lines += [
        f"Camera.width: {camera.width}", f"Camera.height: {camera.height}", f"Camera.fps: {s.fps:g}",
        "Camera.RGB: 1",
        "Stereo.T_c1_c2: !!opencv-matrix", "  rows: 4", "  cols: 4", "  dt: f",
        "  data: [" + ", ".join(f"{v:.6f}" for v in extrinsics.ravel()) + "]",
        f"Stereo.ThDepth: {s.close_depth_baselines:.1f}",
        f"ORBextractor.nFeatures: {s.features}", f"ORBextractor.scaleFactor: {s.scale_factor:g}",
        f"ORBextractor.nLevels: {s.pyramid_levels}", f"ORBextractor.iniThFAST: {s.fast_initial}",
        f"ORBextractor.minThFAST: {s.fast_min}",
        # read (and required) by ORB-SLAM3's settings parser even without a viewer
        "Viewer.KeyFrameSize: 0.6", "Viewer.KeyFrameLineWidth: 2.0", "Viewer.GraphLineWidth: 1.0",
        "Viewer.PointSize: 2.0", "Viewer.CameraSize: 0.7", "Viewer.CameraLineWidth: 3.0", "Viewer.ViewpointX: 0.0",
        "Viewer.ViewpointY: -100.0", "Viewer.ViewpointZ: -0.1", "Viewer.ViewpointF: 2000.0",
    ]
    return "\n".join(lines) + "\n"


@dataclass
class OrbSlamRun:
    """One ORB-SLAM3 run over a sequence."""

    poses: np.ndarray  # (N, 4, 4) camera-to-world of the left camera, first = identity
    tracked: np.ndarray  # (N,) bool: ORB-SLAM3 gave the frame a pose (the others hold the previous one)
    size: str  # processing size, "WxH" or "native"
    track_ms: list[float]  # each track call (feature extraction, stereo matching, tracking)
    loop_s: float  # wall time of the feeding loop (paced), images read included
    cpu_s: float  # CPU seconds of the process over the loop, all threads (local mapping, loop closing too)
    vocabulary_load_s: float
    paced: bool

    def summary(self) -> dict:
        """The JSON-able part (no poses) for ``run.json``."""
        n = len(self.tracked)
        return {"frames": n, "untracked_frames": int(n - self.tracked.sum()), "size": self.size,
                "track_ms_mean": float(np.mean(self.track_ms)), "loop_s": self.loop_s,
                "frames_per_second": n / self.loop_s if self.loop_s > 0 else None,
                "cpu_ms_per_frame": 1e3 * self.cpu_s / n, "vocabulary_load_s": self.vocabulary_load_s,
                "paced": self.paced}


def processing_camera(camera: Camera, size: tuple[int, int] | None) -> Camera:
    """The camera at the processing size (``None``: native)."""
    return camera if size is None else camera.scaled(*size)


def frame_times(sequence: KittiSequence) -> np.ndarray:
    """Timestamps (s) of the frames: ``times.txt`` where the clip has it, else KITTI's 10 Hz from its indices."""
    if sequence.timestamps:
        times = np.asarray(sequence.timestamps, dtype=np.float64)
    else:
        times = KITTI_FRAME_INTERVAL_S * np.asarray(sequence.frame_indices, dtype=np.float64)
    if np.any(np.diff(times) <= 0):
        raise OrbSlamError(f"sequence {sequence.sequence}: frame timestamps do not increase")
    return times


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _quaternion_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    q = np.array([qw, qx, qy, qz]) / np.linalg.norm([qw, qx, qy, qz])
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def read_tum_trajectory(path: Path, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ORB-SLAM3's TUM trajectory matched to the frames by timestamp: (poses (N, 4, 4), tracked (N,)).

    Frames without a row hold the previous pose (the first rows before any tracked frame: the first tracked
    pose); the result is rebased so that frame 0 is the identity."""
    rows = [line.split() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    poses = np.tile(np.eye(4), (len(times), 1, 1))
    tracked = np.zeros(len(times), dtype=bool)
    # the file's stamps have 6 decimals: nearest frame within a quarter of the smallest interval
    tolerance = 0.25 * float(np.min(np.diff(times))) if len(times) > 1 else 1e-3
    for row in rows:
        if len(row) != 8:
            raise OrbSlamError(f"{path}: expected 8 numbers a row (t x y z qx qy qz qw), found {len(row)}")
        stamp, tx, ty, tz, qx, qy, qz, qw = (float(v) for v in row)
        i = int(np.argmin(np.abs(times - stamp)))
        if abs(times[i] - stamp) > tolerance:
            continue
        poses[i, :3, :3] = _quaternion_matrix(qx, qy, qz, qw)
        poses[i, :3, 3] = (tx, ty, tz)
        tracked[i] = True
    if not tracked.any():
        raise OrbSlamError(f"ORB-SLAM3 tracked none of the {len(times)} frames ({path} has {len(rows)} rows)")
    first = int(np.argmax(tracked))
    poses[:first] = poses[first]
    for i in range(first + 1, len(poses)):
        if not tracked[i]:
            poses[i] = poses[i - 1]
    return np.linalg.inv(poses[0]) @ poses, tracked


def run_orbslam3(sequence: KittiSequence, size: tuple[int, int] | None, vocabulary: Path, workdir: Path,
                 settings: OrbSlamSettings | None = None, pace: bool = True) -> OrbSlamRun:
    """ORB-SLAM3 stereo over ``sequence`` in this process (see :func:`run_isolated` for a crash-safe run).

    ``workdir`` receives the settings file and ORB-SLAM3's trajectory; ``pace=False`` feeds frames as fast as
    tracking goes (not upstream's protocol: local mapping may fall behind)."""
    pos = require_pyorbslam3()
    camera = processing_camera(sequence.camera, size)
    times = frame_times(sequence)
    workdir.mkdir(parents=True, exist_ok=True)
    settings_file = workdir / "orbslam3.yaml"
    settings_file.write_text(settings_yaml(camera, settings))

    started = time.perf_counter()
    slam = pos.Slam(vocab_file=str(vocabulary), settings_file=str(settings_file), sensor=pos.Sensor.STEREO,
                    use_viewer=False)
    vocabulary_load_s = time.perf_counter() - started
    track_ms: list[float] = []
    try:
        cpu_before, loop_start = _cpu_s(), time.perf_counter()
        for i in range(len(sequence)):
            frame = sequence.frame(i)
            left, right = (resize(to_gray(normalize_image(image, name)), camera.width, camera.height)
                           for image, name in ((frame.left, "left"), (frame.right, "right")))
            t0 = time.perf_counter()
            slam.track_stereo(left, right, float(times[i]))
            elapsed = time.perf_counter() - t0
            track_ms.append(1e3 * elapsed)
            if pace and i + 1 < len(sequence):  # as stereo_kitti.cc: wait out the frame interval
                time.sleep(max(0.0, (times[i + 1] - times[i]) - elapsed))
        loop_s, cpu_s = time.perf_counter() - loop_start, _cpu_s() - cpu_before
    finally:
        slam.shutdown()  # joins local mapping and loop closing: the final poses exist only after it
    trajectory = workdir / "orbslam3_tum.txt"
    slam.save_trajectory_tum(str(trajectory))
    if not trajectory.is_file():
        raise OrbSlamError(f"ORB-SLAM3 wrote no trajectory to {trajectory}")
    poses, tracked = read_tum_trajectory(trajectory, times)
    size_text = "native" if size is None else f"{size[0]}x{size[1]}"
    return OrbSlamRun(poses, tracked, size_text, track_ms, loop_s, cpu_s, vocabulary_load_s, pace)


@dataclass
class IsolatedRun:
    """What a child-process run left: poses and its ``run.json`` summary."""

    poses: np.ndarray
    summary: dict
    wall_s: float  # the whole child process, start-up and vocabulary loading included


def run_isolated(data_root: str | Path, sequence: str, size: str, out: str | Path, max_frames: int | None = None,
                 pace: bool = True, timeout_s: float = 900.0) -> IsolatedRun:
    """:func:`run_orbslam3` in a child process (``python -m egomotion.baselines.orbslam3``): a crash of the
    C++ library raises ``OrbSlamError`` (naming its log) instead of ending the caller."""
    from ..estimator_options import parse_size

    require_pyorbslam3()  # fail here, with the hint, rather than in the child
    parse_size(size)  # a bad size is the caller's ValueError, not a child's exit status
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "egomotion.baselines.orbslam3", "--data", str(data_root), "--sequence",
               sequence, "--size", size, "--out", str(out)]
    if max_frames is not None:
        command += ["--max-frames", str(max_frames)]
    if not pace:
        command.append("--no-pace")
    log = out / "orbslam3.log"
    started = time.perf_counter()
    with open(log, "w") as log_file:
        try:
            result = subprocess.run(command, stdout=log_file, stderr=subprocess.STDOUT, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise OrbSlamError(f"ORB-SLAM3 on {sequence} at {size} ran past {timeout_s:.0f} s (log: {log})") from None
    wall_s = time.perf_counter() - started
    if result.returncode != 0:
        tail = log.read_text(errors="replace").strip().splitlines()[-3:]
        raise OrbSlamError(f"ORB-SLAM3 on {sequence} at {size} exited with {result.returncode} "
                           f"(log: {log}): {' | '.join(tail)}")
    return IsolatedRun(read_kitti_poses(out / "poses.txt"), json.loads((out / "run.json").read_text()), wall_s)


def main(argv: list[str] | None = None) -> int:
    from ..estimator_options import parse_size

    parser = argparse.ArgumentParser(description="ORB-SLAM3 stereo on a KITTI sequence: poses.txt and run.json.")
    parser.add_argument("--data", default=default_data_root(),
                        help="KITTI odometry root (holds sequences/); also where the vocabulary's training frames "
                             "are looked for, then in the shared data folder")
    parser.add_argument("--sequence", required=True, help="sequence name, e.g. 00")
    parser.add_argument("--size", default="448x128", help="processing size WxH or 'native' (default 448x128)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    parser.add_argument("--vocabulary-data", default=None,
                        help="folder holding the vocabulary's training frames (default: --data, then "
                             "$EGOMOTION_SHARED_DATA or ../shared/data)")
    parser.add_argument("--no-pace", dest="pace", action="store_false",
                        help="feed frames as fast as tracking goes (not upstream's 10 Hz protocol)")
    args = parser.parse_args(argv)
    try:
        size = parse_size(args.size)
        sequence = open_kitti_sequence(args.data, args.sequence).truncated(args.max_frames)
        require_pyorbslam3()  # before the vocabulary: without the wheel, training it (or missing its frames) is moot
        vocabulary = _vocabulary(args.vocabulary_data, args.data)
        run = run_orbslam3(sequence, size, vocabulary, Path(args.out), pace=args.pace)
    except (ValueError, MissingExtraError, OrbSlamError, VocabularyError) as error:  # DatasetError is a ValueError
        print(f"error: {error}", file=sys.stderr)
        return 2
    out = Path(args.out)
    write_kitti_poses(out / "poses.txt", run.poses)
    summary = {**run.summary(), "sequence": args.sequence, "data": str(args.data), "vocabulary": str(vocabulary),
               "settings": asdict(OrbSlamSettings())}
    (out / "run.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"ORB-SLAM3 {args.sequence} {run.size}: {summary['frames']} frames, {summary['untracked_frames']} "
          f"untracked, {summary['track_ms_mean']:.1f} ms a track call -> {out / 'poses.txt'}", file=sys.stderr)
    return 0


def _vocabulary(explicit: str | None, data: str) -> Path:
    """The cached vocabulary, trained from the first of these folders that holds its training frames."""
    candidates = [explicit] if explicit else [data, default_data_root()]
    errors = []
    for root in candidates:
        try:
            return vocabulary_path(root, log=lambda m: print(m, file=sys.stderr))
        except VocabularyError as error:
            errors.append(str(error))
    raise VocabularyError("; ".join(errors))


if __name__ == "__main__":
    raise SystemExit(main())
