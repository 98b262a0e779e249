"""The main job: a sequence's motions (:func:`egomotion.odometry.estimate_sequence`) and the files written from
them: poses, per-frame stats, metrics and plots.

``egomotion run``, the batch service and (for its output files) ``egomotion stream`` share it.
"""
from __future__ import annotations

import csv
import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from .data.sequence import StereoSequence
from .estimator import Estimator
from .files import write_atomically
from .motion import Motion
from .data.sequence import frame_times
from .odometry import ProgressCallback, estimate_sequence
from .poses import accumulate, write_kitti_poses, write_tum_poses

MOTION_CSV_FIELDS = ["frame", "status", "inlier_ratio", "tx", "ty", "tz", "wx", "wy", "wz", "reason"]


@dataclass
class SequenceResult:
    """What a sequence run produced: one Motion per consecutive pair, poses (first = identity). The motions keep
    their per-pixel maps only where the run was asked to (``run_sequence(keep_maps=...)``) and where it drew an
    overlay."""

    motions: list[Motion]
    poses: np.ndarray
    metrics: dict | None = None
    files: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0


def write_motion_csv(path: Path, motions: Sequence[Motion], first_index: int = 0) -> None:
    """Per frame pair: status, inlier ratio, motion, and each stage's time in ms."""
    stages = sorted({k for m in motions for k in m.timings_ms})
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(MOTION_CSV_FIELDS + [f"ms_{s}" for s in stages])
        for i, m in enumerate(motions):
            t = m.pose[:3, 3]
            writer.writerow(
                [first_index + i + 1, m.status, f"{m.inlier_ratio:.5f}", *(f"{x:.6f}" for x in t),
                 *(f"{x:.7f}" for x in m.w), m.reason or ""]
                + [f"{m.timings_ms.get(s, 0.0):.3f}" for s in stages]
            )


def rebased_ground_truth(sequence: StereoSequence) -> np.ndarray | None:
    """The ground-truth poses ``(N, 4, 4)`` rebased so that the first frame is the identity, like the estimate
    (what the metrics and the trajectory plot compare against); None without ground truth."""
    if sequence.gt_poses is None:
        return None
    return np.linalg.inv(sequence.gt_poses[0]) @ sequence.gt_poses


def write_results(
    sequence: StereoSequence,
    motions: Sequence[Motion],
    out_dir: str | Path,
    *,
    config: dict,
    frontend: str,
    wall_s: float,
    model_id: str = "",
    lengths: Sequence[float] | str = "auto",
    overlays: int = 3,
    plots: bool = True,
    extra_metrics: dict | None = None,
) -> SequenceResult:
    """Write ``poses.txt``, ``poses.tum``, ``motion.csv``, ``metrics.json`` (with ground truth), ``trajectory.png``
    and ``overlays`` inlier-mask overlays for the motions of ``sequence`` into ``out_dir``.

    ``config``, ``frontend`` and ``model_id`` (the front end's weights or parameters) describe the estimator
    (recorded in the metrics); ``wall_s`` is the
    time the motions took, for the frames/s figure. ``lengths``: t_rel segment lengths in metres, or ``auto`` /
    ``kitti`` / ``ours`` (``egomotion.evaluation.odometry.resolve_lengths``)."""
    from .evaluation.odometry import evaluate_odometry, resolve_lengths
    from .evaluation.plots import plot_trajectory, save_inlier_overlay

    if len(motions) != len(sequence) - 1:
        raise ValueError(f"{len(motions)} motions for {len(sequence)} frames (need one per consecutive pair)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    poses = accumulate([m.pose for m in motions])
    # every file appears whole (a service serves them while a job is still writing)
    write_atomically(out / "poses.txt", lambda path: write_kitti_poses(path, poses))
    write_atomically(out / "poses.tum", lambda path: write_tum_poses(path, frame_times(sequence), poses))
    write_atomically(out / "motion.csv", lambda path: write_motion_csv(path, motions, sequence.frame_indices[0]))
    for name in ("poses.txt", "poses.tum", "motion.csv"):
        files[name] = str(out / name)

    gt = rebased_ground_truth(sequence)
    metrics = None
    if gt is not None:
        metrics = evaluate_odometry(gt, poses, lengths=resolve_lengths(lengths, gt)).to_dict()
        metrics["frames"] = len(poses)
        metrics["no_estimate_frames"] = sum(not m.ok for m in motions)
        metrics["frames_per_second"] = len(motions) / wall_s if wall_s > 0 else None
        metrics["config"] = config
        metrics["frontend"] = frontend
        metrics["model_id"] = model_id
        metrics.update(extra_metrics or {})
        write_atomically(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
        files["metrics.json"] = str(out / "metrics.json")
    if plots:
        def overlay(k: int) -> tuple[str, Path]:
            name = f"inliers_{sequence.frame_indices[k]:06d}.png"
            image = sequence.frame(k).left
            write_atomically(out / name, lambda path: save_inlier_overlay(path, image, motions[k].inlier_mask,
                                                                          valid=motions[k].judged_mask()))
            return name, out / name

        drawn = [k for k in overlay_positions(len(motions), overlays)
                 if sequence.frame_indices[k] not in sequence.unreadable]  # a skipped frame: no image to draw on
        # the overlays on threads beside the trajectory (decoding and PNG writes release the GIL): at native size
        # they were most of the run's serial tail
        with ThreadPoolExecutor(max_workers=2) as pool:
            pending = [pool.submit(overlay, k) for k in drawn]
            write_atomically(out / "trajectory.png",
                             lambda path: plot_trajectory(path, poses, gt, title=f"sequence {sequence.sequence}"))
            files["trajectory.png"] = str(out / "trajectory.png")
            for future in pending:
                name, path = future.result()
                files[name] = str(path)
    return SequenceResult(list(motions), poses, metrics, files, wall_s)


def overlay_positions(count: int, overlays: int) -> list[int]:
    """The motion positions, out of ``count``, that :func:`write_results` draws ``overlays`` inlier overlays
    of: spread evenly, the first and the last included."""
    overlays = min(overlays, count)
    return sorted(set(np.linspace(0, count - 1, num=overlays, dtype=int).tolist())) if overlays > 0 else []


def run_sequence(
    sequence: StereoSequence,
    estimator: Estimator,
    out_dir: str | Path,
    lengths: Sequence[float] | str = "auto",
    overlays: int = 3,
    progress: ProgressCallback | None = None,
    should_cancel: Callable[[], bool] | None = None,
    plots: bool = True,
    processes: int = 1,
    keep_maps: Iterable[int] = (),
    progress_maps: bool = True,
) -> SequenceResult:
    """The main job: estimate every frame pair of ``sequence`` (on ``processes`` processes where the front end
    allows: :func:`egomotion.odometry.estimate_sequence`), then :func:`write_results`.

    The motions returned keep their per-pixel maps at the positions in ``keep_maps`` and where an overlay is
    drawn, no others: ``progress`` sees every motion whole (the service saves each frame's maps there), unless
    ``progress_maps`` is False (see :func:`egomotion.odometry.estimate_sequence`)."""
    started = time.perf_counter()
    kept = set(keep_maps) | (set(overlay_positions(len(sequence) - 1, overlays)) if plots else set())
    motions = estimate_sequence(sequence, estimator, progress, should_cancel, processes=processes,
                                keep_maps=kept.__contains__, progress_maps=progress_maps)
    wall = time.perf_counter() - started
    return write_results(sequence, motions, out_dir, config=estimator.config.describe(),
                         frontend=estimator.frontend.name, model_id=estimator.frontend.model_id, wall_s=wall,
                         lengths=lengths,
                         overlays=overlays, plots=plots)
