"""Evaluation: KITTI odometry (devkit drift, ATE, RPE), depth, flow, inlier-only metrics and plots.

Odometry lives in :mod:`egomotion.evaluation.odometry` (re-exported here), trajectory alignment in
:mod:`egomotion.evaluation.alignment`, pictures in :mod:`egomotion.evaluation.plots` (imports
matplotlib when called). Per-image scoring and dataset tallies, shared by the ``eval`` commands and the
report, are in :mod:`egomotion.evaluation.scoring`; prediction files are read by
:mod:`egomotion.evaluation.prediction_files` and the evaluation datasets found by
:mod:`egomotion.evaluation.datasets`. The report (:mod:`egomotion.report`) only runs and lays them out.
Protocols: ``docs/evaluation-odometry.md``.
"""
from .alignment import Similarity, align_trajectory, umeyama
from .odometry import (
    DEFAULT_LENGTHS,
    KITTI_LENGTHS,
    ErrorStats,
    OdometryMetrics,
    PooledOdometry,
    SegmentErrors,
    evaluate_odometry,
    pool_sequences,
    relative_pose_error,
    segment_errors,
)

__all__ = [
    "DEFAULT_LENGTHS", "KITTI_LENGTHS", "ErrorStats", "OdometryMetrics", "PooledOdometry", "SegmentErrors",
    "Similarity", "align_trajectory", "evaluate_odometry", "pool_sequences", "relative_pose_error",
    "segment_errors", "umeyama",
]
