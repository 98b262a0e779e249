"""The main job: run the estimator over a sequence and write poses, per-frame stats, metrics and plots.

``egomotion run``, the batch service and (for its output files) ``egomotion stream`` share it.
"""
from __future__ import annotations

import csv
import json
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from .data.kitti import KittiSequence
from .estimator import Estimator, Measurement, PreparedFrame
from .images import ImageError
from .motion import Motion
from .data.sequence import frame_times
from .poses import accumulate, write_kitti_poses, write_tum_poses
from .windowed import FinalMotions

ProgressCallback = Callable[[int, int, Motion], None]  # (frames done, frames total, last motion)

MOTION_CSV_FIELDS = ["frame", "status", "inlier_ratio", "tx", "ty", "tz", "wx", "wy", "wz", "reason"]


class Cancelled(Exception):
    """Raised inside a sequence run when its cancel check answers True."""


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


def estimate_sequence(
    sequence: KittiSequence,
    estimator: Estimator,
    progress: ProgressCallback | None = None,
    should_cancel: Callable[[], bool] | None = None,
    overlap: bool = True,
    processes: int = 1,
    read_ahead: bool = True,
    keep_maps: Callable[[int], bool] | None = None,
    progress_maps: bool = True,
) -> list[Motion]:
    """One Motion per consecutive frame pair; each image is decoded once.

    ``keep_maps(position)``: whether the motion at that position keeps its per-pixel maps once ``progress`` has
    seen it (else :meth:`Motion.without_maps`, which bounds a long run's memory); None keeps them all.
    ``progress_maps=False``: ``progress`` does not need the maps where ``keep_maps`` drops them, so the processes
    that share the pairs do not send them (~3 MB a pair at native size).

    ``processes`` > 1: the pairs are split over that many forked processes (``egomotion.parallel``; batch runs
    with a fork-safe front end only, else one process), which give the same motions.

    Each pair gets the motion of the pair before it as its ``prior`` (``Estimator.motion_prior``: the classical
    front end's flow guess) when the estimator uses one, except where the chain restarts (the first pair, after a
    skipped frame, and every ``config.motion_prior_block`` frames by frame index). At those restarts it is the
    fallback of the pair's sparse guide instead (``Estimator.restart_fallback``).

    Three stages run at once, each on its own thread: decoding frame i+3 (PNG decoding releases the GIL;
    ~6 ms a frame), the front end of pair (i+1, i+2) (``Estimator.measure``: OpenCV or onnxruntime, also
    GIL-free) and the geometry of pair (i, i+1) (``Estimator.solve``, on the calling thread). With a motion
    prior the front end of a pair must wait for the motion before it, so the front-end thread does the next
    frame's own work instead (``Estimator.prepare``: resize, SGBM) while this pair's flow and geometry run.
    With the windowed refinement on (``Estimator.pose_window``) each motion's pose is the refinement of the window
    of pairs from it on (``egomotion.windowed.FinalMotions``), and ``progress`` sees it once final, the window's
    size - 1 pairs later; the priors are the two-frame motions, as without it.
    The two-frame motions are exactly those of calling ``estimator.step`` pair by pair (with the prior); ``overlap=False``
    does just that (one pair at a time, decoding still ahead unless ``read_ahead=False``). An error in any pair
    is raised in sequence order."""
    from .parallel import estimate_in_processes, usable_processes

    count = usable_processes(estimator, processes, len(sequence) - 1)
    if count > 1:
        return estimate_in_processes(sequence, estimator, count, progress, should_cancel, keep_maps,
                                     send_maps=None if progress_maps else keep_maps)
    motions: list[Motion] = []
    total = len(sequence) - 1
    latest: list[Motion] = []  # the last pair's two-frame motion: the next pair's prior

    def finish(measurement: Measurement) -> None:
        add(estimator.solve(measurement), measurement)

    def emit(motion: Motion) -> None:
        motions.append(motion)
        if progress is not None:
            progress(len(motions), total, motion)
        if keep_maps is not None and not keep_maps(len(motions) - 1):
            motions[-1] = motion.without_maps()

    # with the windowed refinement a motion is handed on once final, the window's size - 1 pairs later
    window = estimator.pose_window() if hasattr(estimator, "pose_window") else None  # duck-typed ones have none
    final = None if window is None else FinalMotions(window, emit)

    def add(motion: Motion, measurement: Measurement | None = None) -> None:
        latest[:] = [motion]
        if final is None:
            emit(motion)
        elif measurement is None:  # a skipped pair: the chain breaks
            final.add(motion)
        else:
            final.add(motion, measurement.output.flow, measurement.output.disparity, measurement.camera)

    with_right = estimator.uses_right_image  # the learned front end reads the left images only
    skipped_shape = estimator.processing_camera(sequence.camera).size[::-1]  # (h, w) of a skipped pair's mask
    camera = sequence.camera
    with_prior = getattr(estimator, "uses_motion_prior", False)  # duck-typed estimators (the OpenCV peer) take none
    prepare_ahead = overlap and with_prior  # else overlap runs the next pair's front end during this geometry
    preparing: tuple[object, Future] | None = None  # (the frame, Estimator.prepare of it) done ahead

    last_pair: tuple[int, int] | None = None  # frame indices of the last pair estimated

    def guides(start, end) -> dict[str, np.ndarray | None]:
        """``measure``'s guides of the pair (start, end) from the motion of the pair that ended at ``start``, if it
        spanned as many frames: after a skipped frame the bridging pair's motion covers two frames and is no guess
        for one (the worker's rule). At a chain's restart that motion is only the fallback of its sparse guide."""
        if not (with_prior and latest and last_pair is not None and last_pair[1] == start.index
                and last_pair[1] - last_pair[0] == end.index - start.index):
            return {"prior": None}
        return estimator.guides(latest[0], start.index)

    def prepared_for(frame) -> PreparedFrame | None:
        """The frame's prepare() if it was done ahead (an error in it: None, measure() then reports it)."""
        if preparing is None or preparing[0] is not frame:
            return None
        try:
            return preparing[1].result()
        except Exception:  # noqa: BLE001 - measure() meets the same problem and raises it for its pair
            return None

    reading = ThreadPoolExecutor(max_workers=1, thread_name_prefix="frame-reader") if read_ahead else _InPlace()
    with reading as reader, \
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="frontend") as frontend:
        upcoming = reader.submit(sequence.frame, 0, with_right)
        previous = None
        measuring: Future[Measurement] | None = None  # the front end of the pair after the one being solved
        for i in range(len(sequence)):
            if should_cancel is not None and should_cancel():
                upcoming.cancel()
                raise Cancelled()
            try:
                frame = upcoming.result()
            except Exception as error:
                if not (sequence.skip_unreadable and isinstance(error, ImageError)):
                    if measuring is not None:  # the pairs before the bad frame first, as step by step would
                        finish(measuring.result())
                    raise
                frame = None  # skipped: sequence.unreadable names the file and the problem
            if i + 1 < len(sequence):
                upcoming = reader.submit(sequence.frame, i + 1, with_right)
            if i > 0 and (frame is None or previous is None):  # no pair here: pose held (docs/architecture.md)
                if measuring is not None:  # the pairs before it first, in sequence order
                    finish(measuring.result())
                    measuring = None
                add(Motion.no_estimate(sequence.skipped_pair_reason(i), skipped_shape))
            elif previous is not None:  # previous is older than i-1 after a skip: this pair bridges the gap
                if prepare_ahead:
                    # previous's own work: done ahead, or now (never beside the next frame's: one SGBM at a time)
                    ready = prepared_for(previous) or estimator.prepare(previous.left, previous.right, camera)
                    preparing = None
                    if i + 1 < len(sequence):
                        preparing = (frame, frontend.submit(estimator.prepare, frame.left, frame.right, camera))
                    finish(estimator.measure(previous.left, previous.right, frame.left, camera, ready,
                                             **guides(previous, frame)))
                    last_pair = (previous.index, frame.index)
                elif not overlap:
                    guide = guides(previous, frame) if with_prior else {}  # duck-typed ones take none
                    finish(estimator.measure(previous.left, previous.right, frame.left, camera, **guide))
                    last_pair = (previous.index, frame.index)
                else:
                    ready, measuring = measuring, frontend.submit(
                        estimator.measure, previous.left, previous.right, frame.left, camera)
                    if ready is not None:
                        finish(ready.result())
            if frame is not None:
                previous = frame
        if measuring is not None:
            finish(measuring.result())
    if final is not None:
        final.flush()
    return motions


class _InPlace:
    """An executor that runs what it is given at once, on the calling thread (``read_ahead=False``)."""

    def __enter__(self) -> "_InPlace":
        return self

    def __exit__(self, *exc) -> None:
        return None

    def submit(self, fn, *args, **kwargs) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as error:  # noqa: BLE001 - handed to whoever asks for the result
            future.set_exception(error)
        return future


def warm_start_position(sequence: KittiSequence, estimator: Estimator, position: int) -> int:
    """Where a run of ``sequence``'s pairs must begin for those from ``position`` (a restart of the chain of motion
    priors: a chunk's start) to be one process's motions. ``position`` itself, unless its pair finds no guide of its
    own (:meth:`Estimator.guides_itself`) and so, in one process, is guided by the previous motion
    (``Estimator.restart_fallback``); then the restart before it, and so on back to one that guides itself or to
    the first frame. Costs one sparse estimate a restart it looks at, and the run then estimates the pairs before
    ``position`` again (never on the shared KITTI clips, whose sparse guide always finds a pose)."""
    if not getattr(estimator, "uses_motion_prior", False):
        return position
    from .estimator import prior_chain_starts

    restarts = [p for p in prior_chain_starts(sequence.frame_indices, estimator.config.motion_prior_block)
                if 0 < p <= position and p + 1 < len(sequence)]
    for candidate in reversed(restarts):
        try:
            start, following = sequence.frame(candidate), sequence.frame(candidate + 1, right=False)
        except ImageError:  # no pair there: a skipped frame restarts the chain without a fallback anyway
            return candidate
        if estimator.guides_itself(start.left, start.right, following.left, sequence.camera):
            return candidate
    return 0


def rebased_ground_truth(sequence: KittiSequence) -> np.ndarray | None:
    """The ground-truth poses ``(N, 4, 4)`` rebased so that the first frame is the identity, like the estimate
    (what the metrics and the trajectory plot compare against); None without ground truth."""
    if sequence.gt_poses is None:
        return None
    return np.linalg.inv(sequence.gt_poses[0]) @ sequence.gt_poses


def write_results(
    sequence: KittiSequence,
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
    write_kitti_poses(out / "poses.txt", poses)
    write_tum_poses(out / "poses.tum", frame_times(sequence), poses)
    write_motion_csv(out / "motion.csv", motions, sequence.frame_indices[0])
    files["poses.txt"], files["motion.csv"] = str(out / "poses.txt"), str(out / "motion.csv")
    files["poses.tum"] = str(out / "poses.tum")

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
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
        files["metrics.json"] = str(out / "metrics.json")
    if plots:
        def overlay(k: int) -> tuple[str, Path]:
            name = f"inliers_{sequence.frame_indices[k]:06d}.png"
            save_inlier_overlay(out / name, sequence.frame(k).left, motions[k].inlier_mask,
                                valid=motions[k].judged_mask())
            return name, out / name

        drawn = [k for k in overlay_positions(len(motions), overlays)
                 if sequence.frame_indices[k] not in sequence.unreadable]  # a skipped frame: no image to draw on
        # the overlays on threads beside the trajectory (decoding and PNG writes release the GIL): at native size
        # they were most of the run's serial tail
        with ThreadPoolExecutor(max_workers=2) as pool:
            pending = [pool.submit(overlay, k) for k in drawn]
            plot_trajectory(out / "trajectory.png", poses, gt, title=f"sequence {sequence.sequence}")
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
    sequence: KittiSequence,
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
    allows: :func:`estimate_sequence`), then :func:`write_results`.

    The motions returned keep their per-pixel maps at the positions in ``keep_maps`` and where an overlay is
    drawn, no others: ``progress`` sees every motion whole (the service saves each frame's maps there), unless
    ``progress_maps`` is False (see :func:`estimate_sequence`)."""
    started = time.perf_counter()
    kept = set(keep_maps) | (set(overlay_positions(len(sequence) - 1, overlays)) if plots else set())
    motions = estimate_sequence(sequence, estimator, progress, should_cancel, processes=processes,
                                keep_maps=kept.__contains__, progress_maps=progress_maps)
    wall = time.perf_counter() - started
    return write_results(sequence, motions, out_dir, config=estimator.config.describe(),
                         frontend=estimator.frontend.name, model_id=estimator.frontend.model_id, wall_s=wall,
                         lengths=lengths,
                         overlays=overlays, plots=plots)
