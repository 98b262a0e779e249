"""``egomotion report``: every evaluation the data allows, laid out like the paper's tables.

:func:`build_report` runs, for each front end (the classical baseline always; the learned model and
its no-refinement ablation when checkpoints are given), odometry on every sequence with ground
truth, KITTI 2015 flow / stereo depth / inlier quality and Eigen depth when that data is present,
then writes ``OUT/report.json`` (every number), ``OUT/report.md`` (the paper's tables with our rows
beside theirs) and ``OUT/figures/``. See ``docs/evaluation.md``.
"""
from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from ..data.eigen import write_gt_depths
from ..estimator_options import EstimatorOptions
from ..evaluation.paper_tables import all_tables
from ..evaluation.datasets import find_eigen, find_kitti2015, find_odometry_sequences
from .figures import save_trajectories
from .markdown import render
from .runs import Variant, make_estimator, run_eigen, run_kitti2015, run_odometry


@dataclass
class ReportOptions:
    """What ``egomotion report`` was asked to do."""

    data: Path
    out: Path
    frontend: str = "classical"
    checkpoint: str | None = None
    checkpoint_no_refinement: str | None = None
    max_frames: int | None = None  # per odometry sequence
    max_images: int | None = None  # per KITTI 2015 / Eigen set
    lengths: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 50.0)
    estimator: EstimatorOptions = field(default_factory=EstimatorOptions)  # size, RANSAC, ... (frontend per variant)
    eigen_gt: Path | None = None
    allow_pickle: bool = False
    panels: int = 3
    quiet: bool = False


def variants_for(options: ReportOptions) -> list[Variant]:
    """The classical baseline always; the learned model (and its ablation) when asked for."""
    variants = [Variant("classical", "Classical (SGBM + DIS)", "classical")]
    if options.frontend == "learned":
        variants.append(Variant("learned", "Ours, learned", "learned", options.checkpoint, "Ours"))
        if options.checkpoint_no_refinement:
            variants.append(Variant("learned_no_refinement", "Ours, learned, no refinement", "learned",
                                    options.checkpoint_no_refinement, "Ours (no refinement)"))
    return variants


def _commit() -> str | None:
    try:
        result = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5,
                                cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return None
    return result.stdout.strip() or None if result.returncode == 0 else None


def model_size(variants: list[Variant]) -> dict:
    """Parameter counts: this implementation's default networks, and each learned checkpoint's."""
    from ..models.checkpoint import load_checkpoint
    from ..models.networks import count_parameters, model_info

    info = model_info()
    out: dict = {"architecture": {k: info[k] for k in ("flow_params", "disparity_params", "total_params",
                                                       "bottleneck")}, "checkpoints": {}}
    for v in variants:
        if v.checkpoint:
            ckpt = load_checkpoint(v.checkpoint, with_optimizer=False)
            flow, disp = count_parameters(ckpt.networks.flow), count_parameters(ckpt.networks.disparity)
            out["checkpoints"][v.key] = {"flow_params": flow, "disparity_params": disp, "total_params": flow + disp,
                                         "model_id": ckpt.model_id, "checkpoint": v.checkpoint}
    return out


def build_report(options: ReportOptions) -> dict:
    """Run the evaluations, write ``report.json``, ``report.md`` and figures; return the report dict."""
    root, out = Path(options.data), Path(options.out)
    if not root.is_dir():
        raise FileNotFoundError(f"data root not found: {root}")
    if options.max_frames is not None and options.max_frames < 2:
        raise ValueError(f"--max-frames must be at least 2, got {options.max_frames}")
    if options.max_images is not None and options.max_images < 1:
        raise ValueError(f"--max-images must be at least 1, got {options.max_images}")
    out.mkdir(parents=True, exist_ok=True)
    variants = variants_for(options)
    estimators = {v.key: make_estimator(v, options.estimator) for v in variants}
    first = next(iter(estimators.values()))

    report: dict = {
        "meta": {"data": str(root), "out": str(out), "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                 "commit": _commit(), "max_frames": options.max_frames, "max_images": options.max_images,
                 "lengths": list(options.lengths),
                 "config": first.config.describe()},
        "variants": {v.key: {**v.describe(), "model_id": estimators[v.key].frontend.model_id} for v in variants},
        "odometry": {}, "flow": {}, "depth": {}, "model_size": None, "figures": [], "skipped": {},
        "files": {}, "paper": all_tables(),
    }

    names, reason = find_odometry_sequences(root)
    if reason:
        report["skipped"]["odometry"] = reason
    trajectories: dict[str, dict] = {}
    for v in variants:
        if not names:
            break
        result = run_odometry(v, estimators[v.key], root, names, out / "odometry" / v.key, options.max_frames,
                              options.lengths, options.panels, options.quiet)
        report["odometry"][v.key] = result.summary
        report["figures"] += result.figures
        for seq, (gt, est) in result.extra["trajectories"].items():
            trajectories.setdefault(seq, {"gt": gt, "estimates": {}})["estimates"][v.label] = est
    for seq, entry in trajectories.items():
        path = save_trajectories(out / "figures" / f"trajectory_{seq}.png", entry["gt"], entry["estimates"],
                                 f"sequence {seq}")
        report["figures"].insert(0, {"title": f"Trajectories, sequence {seq}", "path": str(path)})
    if options.frontend != "learned" or not options.checkpoint_no_refinement:
        report["skipped"]["ablation"] = ("the refinement ablation needs --frontend learned --checkpoint C "
                                         "--checkpoint-no-refinement C2")

    kitti, reason = find_kitti2015(root)
    if kitti is None:
        report["skipped"]["flow"] = report["skipped"]["stereo2015"] = reason
    else:
        if not kitti.has_flow:
            report["skipped"]["flow"] = f"{kitti.training}: no flow_occ ground truth"
        if not kitti.has_disparity:
            report["skipped"]["stereo2015"] = f"{kitti.training}: no disp_occ_0 ground truth"
        for v in variants:
            result = run_kitti2015(v, estimators[v.key], kitti, out / "kitti2015" / v.key, options.max_images,
                                   options.panels, options.quiet)
            if result.summary["flow"] is not None:
                report["flow"][v.key] = result.summary["flow"]
            if result.summary["stereo2015"] is not None:
                report["depth"].setdefault("stereo2015", {})[v.key] = result.summary["stereo2015"]
            report["figures"] += result.figures
            report["files"][f"kitti2015/{v.key}"] = {**result.extra["files"], "cameras": result.extra["cameras"]}

    eigen, reason = find_eigen(root, options.eigen_gt, options.allow_pickle, options.max_images)
    if eigen is None:
        report["skipped"]["eigen"] = reason
    else:
        gt_depths = eigen.load_gt()
        if gt_depths is None:  # from the velodyne scans: computed once, saved so `eval depth` can use it
            gt_depths = [eigen.gt_depth(i, None).astype(np.float32) for i in range(len(eigen.frames))]
            (out / "eigen").mkdir(parents=True, exist_ok=True)
            write_gt_depths(out / "eigen" / "gt_depths.npz", gt_depths)
            report["files"]["eigen/gt_depths"] = str(out / "eigen" / "gt_depths.npz")
        for v in variants:
            result = run_eigen(v, estimators[v.key], eigen, out / "eigen" / v.key, options.max_images, gt_depths,
                               options.quiet)
            report["depth"].setdefault("eigen", {})[v.key] = result.summary
            report["files"][f"eigen/{v.key}"] = result.extra["files"]

    try:
        report["model_size"] = model_size(variants)
    except ImportError as exc:  # the learned networks' package is not installed
        report["skipped"]["model_size"] = f"egomotion.models unavailable ({exc})"

    (out / "report.json").write_text(json.dumps(report, indent=2, default=_jsonable) + "\n")
    (out / "report.md").write_text(render(_relative_figures(report, out)) + "\n")
    return report


def _relative_figures(report: dict, out: Path) -> dict:
    """A copy with figure paths relative to OUT, so report.md's images resolve wherever OUT is moved."""
    figures = []
    for fig in report["figures"]:
        path = Path(fig["path"])
        try:
            path = path.resolve().relative_to(out.resolve())
        except ValueError:
            pass
        figures.append({**fig, "path": str(path)})
    return {**report, "figures": figures}


def _jsonable(value):
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


__all__ = ["ReportOptions", "build_report", "model_size", "variants_for"]
