"""The evaluations a report runs for one front end ("variant"): odometry, KITTI 2015, Eigen.

Every prediction the report scores is first written to disk in a standard format and read back, so
``egomotion eval ...`` on those files gives the report's numbers exactly:

- ``odometry/<variant>/<seq>/poses.txt`` and ``gt_poses.txt`` (the GT rows of the evaluated frames);
- ``kitti2015/<variant>/flow/NNNNNN_10.png`` (KITTI flow PNG), ``disp_0/NNNNNN_10.png`` (KITTI
  disparity PNG) and ``inliers/NNNNNN_10.png`` (inlier mask), all at the ground truth's size;
- ``eigen/<variant>/pred_depths.npz`` (``depth_NNN``: float32 metres at the GT size), ``inliers.npz``.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..data.kitti_png import read_disparity_png, read_flow_png, write_disparity_png, write_flow_png
from ..estimator_options import EstimatorOptions
from ..images import read_image
from ..evaluation.datasets import EigenSet, Kitti2015Set
from .figures import save_panel
from ..evaluation.prediction_files import read_mask, write_mask
from ..evaluation.scoring import DepthSetting, DepthTally, FlowTally, prepare_disparity, prepare_flow, prepare_mask

STEREO2015_SETTINGS = (DepthSetting("garg", 80.0), DepthSetting(None, 80.0))  # tab:depth, tab:inlier_only_depth
EIGEN_SETTINGS = (DepthSetting("garg", 50.0), DepthSetting("garg", 80.0))


@dataclass
class Variant:
    """One front end as the report evaluates it."""

    key: str  # "classical", "learned", "learned_no_refinement"
    label: str
    frontend: str
    checkpoint: str | None = None
    paper_method: str | None = None  # the paper's row it corresponds to

    def describe(self) -> dict:
        return {"label": self.label, "frontend": self.frontend, "checkpoint": self.checkpoint,
                "paper_method": self.paper_method}


def make_estimator(variant: Variant, options: EstimatorOptions):
    """The Estimator for ``variant`` with the command's shared estimator options."""
    return EstimatorOptions.from_fields({**options.model_dump(), "frontend": variant.frontend,
                                         "checkpoint": variant.checkpoint}).build()


class RecordingFrontend:
    """Wraps a front end and keeps its last output (and the processing-size left image), so the report
    can score the flow and disparity behind each Motion without running the networks twice."""

    def __init__(self, inner: Any, keep: set[int] | None = None) -> None:
        self.inner = inner
        self.name = inner.name
        self.model_id = inner.model_id
        self.keep = keep or set()
        self.calls = 0
        self.last: tuple[np.ndarray, Any] | None = None
        self.kept: dict[int, tuple[np.ndarray, Any]] = {}

    def predict(self, left_t, right_t, left_t1, camera, **options):  # options: prepared, motion_prior
        out = self.inner.predict(left_t, right_t, left_t1, camera, **options)
        self.last = (left_t, out)
        if self.calls in self.keep:
            self.kept[self.calls] = (np.array(left_t, copy=True), out)
        self.calls += 1
        return out

    def __getattr__(self, name: str):  # anything else (config, sessions) comes from the real front end
        return getattr(self.inner, name)


def _progress(total: int, desc: str, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, disable=quiet)


def _panel_indices(count: int, panels: int) -> set[int]:
    """The positions, out of ``count``, of ``panels`` figure panels: spread as a run's overlays are."""
    from ..pipeline import overlay_positions

    return set(overlay_positions(count, panels))


@dataclass
class RunOutput:
    """What one evaluation of one variant produced."""

    summary: dict
    figures: list[dict] = field(default_factory=list)
    extra: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------ odometry


def run_odometry(variant: Variant, estimator, root: Path, names: list[str], out: Path, max_frames: int | None,
                 lengths: tuple[float, ...], panels: int, quiet: bool) -> RunOutput:
    """``run_sequence`` on every sequence; metrics from the written pose files (as ``eval odometry``)."""
    from ..data.kitti import open_kitti_sequence
    from ..evaluation.odometry import evaluate_odometry, pool_sequences
    from ..pipeline import run_sequence
    from ..poses import read_kitti_poses, write_kitti_poses

    sequences, results, figures, trajectories = {}, {}, [], {}
    for name in names:
        sequence = open_kitti_sequence(root, name).truncated(max_frames)
        seq_out = out / name
        keep = _panel_indices(len(sequence) - 1, panels)
        recorder = RecordingFrontend(estimator.frontend, keep)
        estimator.frontend = recorder
        bar = _progress(len(sequence) - 1, f"{variant.key} odometry {name}", quiet)
        try:
            result = run_sequence(sequence, estimator, seq_out, lengths=lengths, overlays=0, keep_maps=keep,
                                  progress=lambda done, total, motion: bar.update(1))
        finally:
            bar.close()
            estimator.frontend = recorder.inner
        write_kitti_poses(seq_out / "gt_poses.txt", sequence.gt_poses)
        gt, est = read_kitti_poses(seq_out / "gt_poses.txt"), read_kitti_poses(seq_out / "poses.txt")
        metrics = evaluate_odometry(gt, est, lengths=lengths)
        results[name] = metrics
        ratios = [m.inlier_ratio for m in result.motions if m.ok]
        sequences[name] = {
            **metrics.to_dict(),
            "mean_inlier_ratio": float(np.mean(ratios)) if ratios else None,
            "no_estimate_frames": sum(not m.ok for m in result.motions),
            "frames_per_second": (len(result.motions) / result.wall_s) if result.wall_s > 0 else None,
            "first_frame": int(sequence.frame_indices[0]), "last_frame": int(sequence.frame_indices[-1]),
            "files": {"poses": str(seq_out / "poses.txt"), "gt_poses": str(seq_out / "gt_poses.txt")},
        }
        trajectories[name] = (gt, est)
        for k, (image, output) in sorted(recorder.kept.items()):
            path = save_panel(out.parent.parent / "figures" / f"panel_{variant.key}_odometry_{name}_{k:06d}.png",
                              image, result.motions[k].inlier_mask, output.flow, output.disparity,
                              f"{variant.label}: sequence {name}, frame {sequence.frame_indices[k]}")
            figures.append({"title": f"{variant.label}, sequence {name}, frame {sequence.frame_indices[k]}: "
                                     f"image, inliers, flow, disparity", "path": str(path)})
    pooled = pool_sequences(results).to_dict()
    summary = {"sequences": sequences, "pooled": pooled}
    test = {n: m for n, m in results.items() if n in ("09", "10")}
    if test:
        summary["pooled_test"] = pool_sequences(test).to_dict()
    return RunOutput(summary, figures, {"trajectories": trajectories})


# ---------------------------------------------------------------------------------------- KITTI 2015


def run_kitti2015(variant: Variant, estimator, data: Kitti2015Set, out: Path, max_frames: int | None,
                  panels: int, quiet: bool) -> RunOutput:
    """Flow (noc / all), stereo depth and disparity, each over all pixels and over RANSAC inliers."""
    ids = data.ids[:max_frames] if max_frames else data.ids
    flow_tally = FlowTally()
    depth_tally = DepthTally(STEREO2015_SETTINGS)
    recorder = RecordingFrontend(estimator.frontend)
    estimator.frontend = recorder
    keep = _panel_indices(len(ids), panels)
    figures, cameras = [], {}
    bar = _progress(len(ids), f"{variant.key} KITTI 2015", quiet)
    try:
        for i, frame_id in enumerate(ids):
            left = read_image(data.image(2, frame_id, 10))
            right = read_image(data.image(3, frame_id, 10))
            following = read_image(data.image(2, frame_id, 11))
            height, width = left.shape[:2]
            camera, source = data.camera(frame_id, width, height)
            cameras[frame_id] = {"fx": camera.fx, "baseline": camera.baseline, "source": source}
            motion = estimator.step(left, right, following, camera)
            image, output = recorder.last
            name = f"{frame_id}_10"
            mask = prepare_mask(motion.inlier_mask, height, width)
            write_mask(out / "inliers" / f"{name}.png", mask)
            mask = read_mask(out / "inliers" / f"{name}.png")
            if data.has_flow:
                flow, _ = prepare_flow(output.flow, output.flow_valid, height, width, resize=True, name=name)
                write_flow_png(out / "flow" / f"{name}.png", flow)
                flow, flow_valid = read_flow_png(out / "flow" / f"{name}.png")
                gt_all, valid_all = read_flow_png(data.flow_gt(frame_id))
                gt_noc, valid_noc = read_flow_png(data.flow_gt(frame_id, noc=True)) if data.has_flow_noc else (None, None)
                flow_tally.add(name, flow, flow_valid, gt_all, valid_all, gt_noc, valid_noc, mask=mask)
            if data.has_disparity:
                disp, _ = prepare_disparity(output.disparity, height, width, resize=True, name=name)
                write_disparity_png(out / "disp_0" / f"{name}.png", disp)
                disp, disp_valid = read_disparity_png(out / "disp_0" / f"{name}.png")
                gt_disp, gt_valid = read_disparity_png(data.disparity_gt(frame_id))
                depth_tally.add_disparity(name, np.where(disp_valid, disp, np.nan), np.where(gt_valid, gt_disp, np.nan),
                                          camera.fx, camera.baseline, 0.0, mask)
            if i in keep:
                path = save_panel(out.parent.parent / "figures" / f"panel_{variant.key}_kitti2015_{frame_id}.png",
                                  image, motion.inlier_mask, output.flow, output.disparity,
                                  f"{variant.label}: KITTI 2015 {frame_id}")
                figures.append({"title": f"{variant.label}, KITTI 2015 {frame_id}: image, inliers, flow, disparity",
                                "path": str(path)})
            bar.update(1)
    finally:
        bar.close()
        estimator.frontend = recorder.inner
    extra = {"cameras": cameras, "files": {"flow": str(out / "flow"), "disparity": str(out / "disp_0"),
                                           "inliers": str(out / "inliers")}}
    summary = {"flow": flow_tally.summary() if data.has_flow else None,
               "stereo2015": depth_tally.summary() if data.has_disparity else None}
    return RunOutput(summary, figures, extra)


# ----------------------------------------------------------------------------------------------- Eigen


def run_eigen(variant: Variant, estimator, data: EigenSet, out: Path, max_frames: int | None,
              gt_depths: list[np.ndarray] | None, quiet: bool) -> RunOutput:
    """Eigen-split depth at the 50 m and 80 m caps, Garg crop, from the disparity front end."""
    from ..evaluation.depth import disparity_to_depth

    frames = data.frames[:max_frames] if max_frames else data.frames
    tally = DepthTally(EIGEN_SETTINGS)
    recorder = RecordingFrontend(estimator.frontend)
    estimator.frontend = recorder
    depths, masks, started = {}, {}, time.perf_counter()
    bar = _progress(len(frames), f"{variant.key} Eigen", quiet)
    try:
        for i, frame in enumerate(frames):
            left = read_image(frame.image_path(data.raw_root))
            right = read_image(frame.image_path(data.raw_root, camera=3))
            following = read_image(data.next_image(frame))
            gt = data.gt_depth(i, gt_depths)
            height, width = gt.shape
            if left.shape[:2] != gt.shape:
                raise ValueError(f"Eigen image {i} ({frame.drive} {frame.frame}): image {left.shape[1]}x"
                                 f"{left.shape[0]} and GT depth {width}x{height} differ in size")
            camera = data.camera(frame, width, height)
            motion = estimator.step(left, right, following, camera)
            _, output = recorder.last
            disp, _ = prepare_disparity(output.disparity, height, width, resize=True, name=f"Eigen image {i}")
            # float32 as saved, so `eval depth` on the saved file reproduces these numbers exactly
            depth = disparity_to_depth(disp, camera.fx, camera.baseline).astype(np.float32)
            depths[f"depth_{i:03d}"] = depth
            masks[f"mask_{i:03d}"] = prepare_mask(motion.inlier_mask, height, width)
            tally.add_depth(f"{i:03d}", depth.astype(np.float64), gt)
            bar.update(1)
    finally:
        bar.close()
        estimator.frontend = recorder.inner
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "pred_depths.npz", **depths)
    np.savez_compressed(out / "inliers.npz", **masks)
    return RunOutput(tally.summary(), [], {"seconds": time.perf_counter() - started,
                                           "files": {"depths": str(out / "pred_depths.npz"),
                                                     "inliers": str(out / "inliers.npz")}})
