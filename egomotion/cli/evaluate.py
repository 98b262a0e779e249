"""``egomotion eval odometry``: KITTI devkit drift, ATE, RPE and end-point drift of a pose file, as JSON.

(``eval flow`` / ``depth`` / ``inliers`` live in ``egomotion.cli.report``.)
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from . import CommandParsers, UserError
from .run import parse_lengths


def load_pose_pair(gt_path: str | Path, est_path: str | Path):
    """Read GT and estimate; returns ``(gt, est, est_frames)``.

    A 13-column estimate (leading frame index, as kitti-odom-eval writes) is matched to the ground
    truth by index (``est_frames``); a plain 12-column one must have a pose for every GT frame.
    """
    import numpy as np

    from ..poses import read_kitti_pose_indices, read_kitti_poses

    gt = read_kitti_poses(gt_path)
    est = read_kitti_poses(est_path)
    est_index = read_kitti_pose_indices(est_path)
    if est_index is None:
        if len(est) != len(gt):
            raise UserError(f"{est_path} has {len(est)} poses but {gt_path} has {len(gt)}: a 12-column estimate "
                            f"needs one pose per ground-truth frame (or write frame indices as a 13th, first column)")
        return gt, est, None
    gt_index = read_kitti_pose_indices(gt_path)
    row_of = {int(i): row for row, i in enumerate(gt_index if gt_index is not None else range(len(gt)))}
    missing = [int(i) for i in est_index if int(i) not in row_of]
    if missing:
        raise UserError(f"{est_path}: frame index {missing[0]} has no ground truth in {gt_path} "
                        f"({len(missing)} such frames)")
    frames = np.array([row_of[int(i)] for i in est_index])
    if np.any(np.diff(frames) <= 0):
        raise UserError(f"{est_path}: frame indices must be strictly increasing")
    return gt, est, frames


def cmd_eval_odometry(args: argparse.Namespace) -> int:
    from ..evaluation.odometry import evaluate_odometry, resolve_lengths

    gt, est, frames = load_pose_pair(args.gt, args.est)
    try:
        lengths = resolve_lengths(parse_lengths(args.lengths), gt)
        metrics = evaluate_odometry(gt, est, lengths=lengths, step=args.step, align=args.align, est_frames=frames)
    except ValueError as exc:  # say which files the problem is in
        raise UserError(f"{args.est} against {args.gt}: {exc}") from None
    out = {"gt": str(args.gt), "est": str(args.est), **metrics.to_dict()}
    print(json.dumps(out, indent=2))
    return 0


def register(parsers: CommandParsers) -> None:
    odo = parsers.eval.add_parser(
        "odometry", help="KITTI devkit t_rel / r_rel, ATE, RPE and end-point drift of a pose file (JSON)",
        description="Evaluate an estimated KITTI pose file against ground truth and print JSON. "
                    "t_rel/r_rel follow the KITTI devkit (segments along the GT path, one start every STEP "
                    "frames, mean over all segments); see docs/evaluation-odometry.md.")
    odo.add_argument("--gt", required=True, help="ground-truth KITTI pose file (12 numbers a row)")
    odo.add_argument("--est", required=True,
                     help="estimated KITTI pose file (12 numbers a row, or a frame index + 12 numbers)")
    odo.add_argument("--lengths", default="auto",
                     help="segment lengths: metres, comma-separated, or 'kitti' (100,...,800), 'ours' (10,...,50) "
                          "or 'auto' (default: kitti for a ground-truth path of 200 m or more, else ours)")
    odo.add_argument("--step", type=int, default=10, help="a segment starts every STEP frames (default 10)")
    odo.add_argument("--align", default="none", choices=["none", "se3", "sim3"],
                     help="Umeyama alignment before the metrics: none (metric stereo, default), se3, sim3")
    odo.set_defaults(func=cmd_eval_odometry)
