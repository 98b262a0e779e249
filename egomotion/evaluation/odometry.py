"""KITTI odometry metrics: devkit drift (t_rel, r_rel), ATE, RPE and end-point drift.

The sub-sequence drift follows the KITTI devkit ``evaluate_odometry.cpp`` exactly:

- distances are accumulated along the *ground-truth* path;
- a segment starts every ``step`` frames (frame indices ``0, step, 2 step, ...`` of the ground truth),
  once for each length; its end frame is the first frame whose distance exceeds start + length;
- ``E = inv(inv(P_first) P_last) · inv(G_first) G_last``; translation error ``‖t_E‖ / length``,
  rotation error ``acos(clamp((tr(R_E) - 1) / 2)) / length`` (``length`` is the nominal length);
- the reported figure is the plain mean over all segments (every segment weighs the same, so
  lengths with more segments weigh more), pooled over all sequences by :func:`pool_sequences`.

When an estimate covers only some ground-truth frames (kitti-odom-eval's 13-column files),
``est_frames`` names them; segments need both ends present, and ATE / RPE use the frames present,
the way kitti-odom-eval does. Both trajectories are first expressed relative to their first
evaluated pose (as kitti-odom-eval does); ``align`` then optionally fits SE(3) or Sim(3)
(Umeyama) before every metric. See ``docs/evaluation-odometry.md``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from .alignment import align_trajectory, normalize_align_mode

DEFAULT_LENGTHS: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 50.0)  # our 28-84 m extracts
KITTI_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)  # the devkit's
DEFAULT_STEP = 10
# "auto" lengths: the devkit's once the ground-truth path holds segments of at least two of them, else ours
AUTO_KITTI_MIN_PATH_M = 200.0
LENGTH_NAMES = ("auto", "kitti", "ours")  # what resolve_lengths takes besides metres


# --------------------------------------------------------------------------------------------- input

def as_pose_array(poses, name: str) -> np.ndarray:
    """``(N, 4, 4)`` float64 copy of ``(N, 4, 4)`` or ``(N, 3, 4)`` poses; ValueError naming ``name``
    for a wrong shape or a NaN / inf entry."""
    try:
        arr = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: poses must be numeric arrays ({exc})") from None
    if arr.ndim != 3 or arr.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"{name}: expected poses of shape (N, 4, 4) or (N, 3, 4), got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name}: no poses")
    bad = ~np.isfinite(arr).all(axis=(1, 2))
    if bad.any():
        raise ValueError(f"{name}: pose {int(np.argmax(bad))} has NaN or inf ({int(bad.sum())} bad poses)")
    if arr.shape[1] == 3:
        full = np.tile(np.eye(4), (arr.shape[0], 1, 1))
        full[:, :3, :] = arr
        return full
    if not np.allclose(arr[:, 3, :], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{name}: last row of every 4x4 pose must be [0, 0, 0, 1]")
    return arr.copy()


def _check_lengths(lengths: Iterable[float]) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in lengths)
    except (TypeError, ValueError):
        raise ValueError(f"lengths must be numbers in metres, got {lengths!r}") from None
    if not out or any(not math.isfinite(v) or v <= 0 for v in out):
        raise ValueError(f"lengths must be positive metres, got {list(out)}")
    return out


def resolve_lengths(lengths: Sequence[float] | str, gt: np.ndarray) -> tuple[float, ...]:
    """Segment lengths from a numbers list or a name: ``kitti`` (the devkit's 100, ..., 800 m), ``ours`` (10, ...,
    50 m, for extracts of tens of metres) or ``auto``: ``kitti`` when the ground-truth path ``gt`` (absolute poses)
    is at least ``AUTO_KITTI_MIN_PATH_M`` long, so that a whole KITTI sequence gives figures comparable with
    published ones, else ``ours``."""
    if isinstance(lengths, str):
        name = lengths.strip().lower()
        if name == "auto":
            long = float(trajectory_distances(as_pose_array(gt, "gt"))[-1]) >= AUTO_KITTI_MIN_PATH_M
            return KITTI_LENGTHS if long else DEFAULT_LENGTHS
        named = {"kitti": KITTI_LENGTHS, "ours": DEFAULT_LENGTHS}
        if name not in named:
            raise ValueError(f"lengths must be metres or one of {', '.join(LENGTH_NAMES)}; got {lengths!r}")
        return named[name]
    return _check_lengths(lengths)


def _check_frames(est_frames, num_est: int, num_gt: int) -> np.ndarray:
    frames = np.asarray(est_frames)
    if frames.ndim != 1 or frames.shape[0] != num_est:
        raise ValueError(f"est_frames must list one ground-truth frame index per estimated pose "
                         f"({num_est}), got shape {frames.shape}")
    if not np.issubdtype(frames.dtype, np.integer):
        if not np.all(np.isfinite(frames)) or not np.all(frames == np.round(frames)):
            raise ValueError("est_frames must be integer frame indices")
        frames = frames.astype(np.int64)
    frames = frames.astype(np.int64)
    if frames.size and (frames.min() < 0 or frames.max() >= num_gt):
        raise ValueError(f"est_frames index out of range: ground truth has {num_gt} poses, "
                         f"indices span {int(frames.min())}..{int(frames.max())}")
    if np.any(np.diff(frames) <= 0):
        raise ValueError("est_frames must be strictly increasing")
    return frames


# ------------------------------------------------------------------------------------------ pieces

def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length (m) at each pose, 0 at the first."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def relative_transforms(first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """``inv(first_i) @ last_i`` for stacks of 4x4 poses.

    A general matrix inverse, as the devkit and kitti-odom-eval use: KITTI's ground-truth rotations
    are orthonormal only to ~1e-7 (6-digit files), which is not negligible against per-frame
    rotations of ~1e-3 rad, so the transpose would give different (published-incompatible) values.
    """
    return np.linalg.inv(first) @ last


def rotation_angles(rotations: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) of each 3x3 matrix, the devkit way: ``acos(clamp((tr - 1) / 2))``."""
    trace = np.trace(rotations, axis1=-2, axis2=-1)
    return np.arccos(np.clip(0.5 * (trace - 1.0), -1.0, 1.0))


def _pose_errors(gt_first, gt_last, est_first, est_last, gt_first_order: bool = False,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Translation norm (m) and rotation angle (rad) of the error between relative motions.

    The devkit's segment error is ``inv(dP) · dG`` (``dP = inv(P_first) P_last``, ``dG`` likewise);
    kitti-odom-eval's and evo's RPE is ``inv(dG) · dP`` (``gt_first_order=True``). They agree for
    exact rotations and differ at the ~1e-7 level of KITTI's non-orthonormal ground truth.
    """
    d_gt, d_est = relative_transforms(gt_first, gt_last), relative_transforms(est_first, est_last)
    error = relative_transforms(d_gt, d_est) if gt_first_order else relative_transforms(d_est, d_gt)
    return np.linalg.norm(error[:, :3, 3], axis=1), rotation_angles(error[:, :3, :3])


@dataclass(frozen=True)
class ErrorStats:
    """Summary of a set of errors (evo's statistics; ``std`` is the population std, ddof 0)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    count: int

    @classmethod
    def of(cls, errors: np.ndarray) -> "ErrorStats | None":
        errors = np.asarray(errors, dtype=np.float64)
        if errors.size == 0:
            return None
        return cls(rmse=float(np.sqrt(np.mean(errors ** 2))), mean=float(np.mean(errors)),
                   median=float(np.median(errors)), std=float(np.std(errors)),
                   min=float(np.min(errors)), max=float(np.max(errors)), count=int(errors.size))

    def to_dict(self) -> dict:
        return {"rmse": self.rmse, "mean": self.mean, "median": self.median, "std": self.std,
                "min": self.min, "max": self.max, "count": self.count}


@dataclass(frozen=True)
class SegmentErrors:
    """Every devkit segment: ground-truth start / end frame, nominal length (m),
    translation error per metre (m/m) and rotation error per metre (rad/m)."""

    first_frame: np.ndarray
    last_frame: np.ndarray
    length: np.ndarray
    t_err: np.ndarray
    r_err: np.ndarray

    def __len__(self) -> int:
        return int(self.length.size)

    @classmethod
    def concatenate(cls, parts: Sequence["SegmentErrors"]) -> "SegmentErrors":
        if not parts:
            empty = np.zeros(0)
            return cls(empty.astype(np.int64), empty.astype(np.int64), empty, empty, empty)
        return cls(*(np.concatenate([getattr(p, f) for p in parts])
                     for f in ("first_frame", "last_frame", "length", "t_err", "r_err")))


def segment_errors(gt: np.ndarray, est: np.ndarray, lengths: Sequence[float] = DEFAULT_LENGTHS,
                   step: int = DEFAULT_STEP, est_frames: np.ndarray | None = None) -> SegmentErrors:
    """The devkit's per-segment errors (``calcSequenceErrors``), vectorised.

    ``gt`` is the full ground truth ``(M, 4, 4)``; ``est`` row ``k`` is the estimate of ground-truth
    frame ``est_frames[k]`` (all frames when ``None``). A segment is kept only if both its first
    and its last frame have an estimate.
    """
    lengths = _check_lengths(lengths)
    num_gt = gt.shape[0]
    frames = np.arange(num_gt) if est_frames is None else np.asarray(est_frames, dtype=np.int64)
    row_of = np.full(num_gt, -1, dtype=np.int64)
    row_of[frames] = np.arange(frames.size)
    dist = trajectory_distances(gt)
    starts = np.arange(0, num_gt, int(step))
    starts = starts[row_of[starts] >= 0]
    first = np.repeat(starts, len(lengths))
    length = np.tile(np.asarray(lengths), starts.size)
    # first index whose distance is strictly greater than dist[first] + length (dist is non-decreasing)
    last = np.searchsorted(dist, dist[first] + length, side="right")
    keep = last < num_gt
    keep[keep] &= row_of[last[keep]] >= 0
    first, last, length = first[keep], last[keep], length[keep]
    t_abs, r_abs = _pose_errors(gt[first], gt[last], est[row_of[first]], est[row_of[last]])
    return SegmentErrors(first, last, length, t_abs / length, r_abs / length)


def _drift_summary(segments: SegmentErrors, lengths: Sequence[float]) -> tuple[float | None, float | None, list[dict]]:
    """Mean over segments (t_rel %, r_rel deg/100 m) overall and per length."""
    def t_pct(v: np.ndarray) -> float | None:
        return float(np.mean(v) * 100.0) if v.size else None

    def r_deg(v: np.ndarray) -> float | None:
        return float(np.degrees(np.mean(v)) * 100.0) if v.size else None

    per_length = []
    for length in lengths:
        sel = segments.length == length
        per_length.append({"length_m": float(length), "t_rel_percent": t_pct(segments.t_err[sel]),
                           "r_rel_deg_per_100m": r_deg(segments.r_err[sel]), "count": int(sel.sum())})
    return t_pct(segments.t_err), r_deg(segments.r_err), per_length


def relative_pose_error(gt, est, delta: float = 1, unit: str = "frames", pairs_from: str = "gt",
                        start_at_first: bool = True,
                        ) -> tuple[ErrorStats | None, ErrorStats | None, list[tuple[int, int]]]:
    """RPE over consecutive pairs ``(i, j)``: translation (m) and rotation (deg) of
    ``inv(inv(G_i) G_j) · inv(P_i) P_j``.

    ``unit="frames"``: pairs ``(0, d), (d, 2d), ...``. ``unit="m"``: evo's consecutive path pairs —
    walk the path of ``pairs_from`` (``"gt"``, or ``"est"`` as evo does by default), and close a pair
    each time the distance walked since the last pair reaches ``delta``; ``start_at_first=False``
    drops frame 0 as the first pair's start (the pairs evo's 2018 releases made, e.g. for the saved
    results in ``kitti_odom_metric_reference``). No alignment is applied here.
    Returns (translation stats, rotation stats, pairs); stats are None without pairs.
    """
    gt = as_pose_array(gt, "gt")
    est = as_pose_array(est, "est")
    if gt.shape[0] != est.shape[0]:
        raise ValueError(f"gt has {gt.shape[0]} poses but est has {est.shape[0]}")
    if not (isinstance(delta, (int, float)) and math.isfinite(delta) and delta > 0):
        raise ValueError(f"delta must be positive, got {delta!r}")
    if unit == "frames":
        if delta != int(delta):
            raise ValueError(f"a delta in frames must be a whole number, got {delta}")
        ids = np.arange(0, gt.shape[0], int(delta))
    elif unit == "m":
        if pairs_from not in ("gt", "est"):
            raise ValueError(f"pairs_from must be 'gt' or 'est', got {pairs_from!r}")
        steps = np.linalg.norm(np.diff((gt if pairs_from == "gt" else est)[:, :3, 3], axis=0), axis=1)
        chosen, walked = [0], 0.0
        for i, s in enumerate(steps, start=1):  # sequential reset: not expressible as one cumsum
            walked += float(s)
            if walked >= delta:
                chosen.append(i)
                walked = 0.0
        ids = np.asarray(chosen if start_at_first else chosen[1:])
    else:
        raise ValueError(f"unit must be 'frames' or 'm', got {unit!r}")
    i, j = ids[:-1], ids[1:]
    if i.size == 0:
        return None, None, []
    t_err, r_err = _pose_errors(gt[i], gt[j], est[i], est[j], gt_first_order=True)
    return ErrorStats.of(t_err), ErrorStats.of(np.degrees(r_err)), list(zip(i.tolist(), j.tolist()))


# -------------------------------------------------------------------------------------- the metrics

@dataclass
class OdometryMetrics:
    """Odometry metrics of one sequence (see the module docstring for the protocol).

    ``t_rel_percent`` / ``r_rel_deg_per_100m`` are None (with ``reason``) when no segment fits.
    ATE, RPE and drift are computed after the chosen alignment on the evaluated frames; RPE is
    between consecutive frames (both the RMSE and kitti-odom-eval's mean are kept).
    """

    t_rel_percent: float | None
    r_rel_deg_per_100m: float | None
    num_segments: int
    lengths: list[float]
    step: int
    per_length: list[dict]
    align: str
    align_scale: float
    ate_rmse_m: float
    ate: ErrorStats
    rpe_trans_rmse_m: float | None
    rpe_rot_rmse_deg: float | None
    rpe_trans_mean_m: float | None
    rpe_rot_mean_deg: float | None
    rpe_pairs: int
    end_point_drift_m: float
    end_point_drift_percent: float | None
    path_length_m: float
    num_poses: int
    reason: str | None = None
    path_length_ratio: float | None = None
    segments: SegmentErrors | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        """JSON-able summary (no per-segment arrays)."""
        return {
            "t_rel_percent": self.t_rel_percent, "r_rel_deg_per_100m": self.r_rel_deg_per_100m,
            "num_segments": self.num_segments, "lengths": list(self.lengths), "step": self.step,
            "per_length": [dict(p) for p in self.per_length], "align": self.align,
            "align_scale": self.align_scale, "ate_rmse_m": self.ate_rmse_m, "ate": self.ate.to_dict(),
            "rpe_trans_rmse_m": self.rpe_trans_rmse_m, "rpe_rot_rmse_deg": self.rpe_rot_rmse_deg,
            "rpe_trans_mean_m": self.rpe_trans_mean_m, "rpe_rot_mean_deg": self.rpe_rot_mean_deg,
            "rpe_pairs": self.rpe_pairs, "end_point_drift_m": self.end_point_drift_m,
            "end_point_drift_percent": self.end_point_drift_percent, "path_length_m": self.path_length_m,
            "path_length_ratio": self.path_length_ratio, "num_poses": self.num_poses, "reason": self.reason,
        }


def evaluate_odometry(gt, est, lengths: Sequence[float] = DEFAULT_LENGTHS, step: int = DEFAULT_STEP,
                      align: str = "none", est_frames: Sequence[int] | np.ndarray | None = None,
                      ) -> OdometryMetrics:
    """Evaluate an estimated trajectory against ground truth.

    ``gt`` and ``est`` are ``(N, 4, 4)`` (or ``(N, 3, 4)``) absolute poses, frame-aligned. With
    ``est_frames`` (the ground-truth frame index of each estimated pose), ``gt`` is the full ground
    truth and ``est`` covers only those frames. ``align``: ``none`` (metric stereo: first frames
    anchored only), ``se3`` or ``sim3`` (Umeyama on positions, applied before every metric).
    Raises ValueError for mismatched lengths, NaN/inf poses, or bad options.
    """
    gt = as_pose_array(gt, "gt")
    est = as_pose_array(est, "est")
    lengths = _check_lengths(lengths)
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
        raise ValueError(f"step must be a positive whole number of frames, got {step!r}")
    align = normalize_align_mode(align)
    if est_frames is None:
        if gt.shape[0] != est.shape[0]:
            raise ValueError(f"gt has {gt.shape[0]} poses but est has {est.shape[0]}: they must match frame "
                             f"for frame (or give est_frames)")
        frames = np.arange(gt.shape[0])
    else:
        frames = _check_frames(est_frames, est.shape[0], gt.shape[0])
    if frames.size < 2:
        raise ValueError("need at least 2 poses to evaluate odometry")

    gt_eval = gt[frames]
    if align == "none":
        # Anchor both at their first evaluated pose. A fitted alignment absorbs the anchor, so there
        # the raw poses are aligned (as evo does; KITTI poses are not exactly rigid, see above).
        gt_eval = relative_transforms(np.repeat(gt_eval[:1], frames.size, axis=0), gt_eval)
        est = relative_transforms(np.repeat(est[:1], frames.size, axis=0), est)
    est_aligned, transform = align_trajectory(gt_eval, est, align)

    # Segment errors are invariant to where either trajectory is anchored; only the scale of a
    # sim3 alignment changes them, and est_aligned carries it.
    segments = segment_errors(gt, est_aligned, lengths, step, frames)
    t_rel, r_rel, per_length = _drift_summary(segments, lengths)
    dist = trajectory_distances(gt)
    path_length = float(dist[frames[-1]] - dist[frames[0]])
    # The estimate's scale in one number: a stereo rig's scale error (baseline, focal length, a disparity bias)
    # shows here directly, where t_rel mixes it with the rotation's drift. Both paths over the evaluated frames
    # only, so that frames missing from the estimate shorten both alike.
    gt_eval_length = float(trajectory_distances(gt_eval)[-1])
    length_ratio = float(trajectory_distances(est_aligned)[-1]) / gt_eval_length if gt_eval_length > 0 else None
    reason = None
    if len(segments) == 0:
        reason = (f"no segment fits: the ground-truth path over the evaluated frames is {path_length:.1f} m, "
                  f"segments need more than {min(lengths):g} m from a start frame (every {step} frames)")

    position_errors = np.linalg.norm(gt_eval[:, :3, 3] - est_aligned[:, :3, 3], axis=1)
    ate = ErrorStats.of(position_errors)
    consecutive = np.flatnonzero(np.diff(frames) == 1)
    rpe_t, rpe_r = _pose_errors(gt_eval[consecutive], gt_eval[consecutive + 1],
                                est_aligned[consecutive], est_aligned[consecutive + 1], gt_first_order=True)
    rpe_t_stats, rpe_r_stats = ErrorStats.of(rpe_t), ErrorStats.of(np.degrees(rpe_r))
    drift = float(position_errors[-1])
    return OdometryMetrics(
        t_rel_percent=t_rel, r_rel_deg_per_100m=r_rel, num_segments=len(segments), lengths=list(lengths),
        step=int(step), per_length=per_length, align=align, align_scale=float(transform.scale),
        ate_rmse_m=ate.rmse, ate=ate,
        rpe_trans_rmse_m=rpe_t_stats.rmse if rpe_t_stats else None,
        rpe_rot_rmse_deg=rpe_r_stats.rmse if rpe_r_stats else None,
        rpe_trans_mean_m=rpe_t_stats.mean if rpe_t_stats else None,
        rpe_rot_mean_deg=rpe_r_stats.mean if rpe_r_stats else None,
        rpe_pairs=int(consecutive.size), end_point_drift_m=drift,
        end_point_drift_percent=100.0 * drift / path_length if path_length > 0 else None,
        path_length_m=path_length, num_poses=int(frames.size), reason=reason,
        path_length_ratio=length_ratio, segments=segments,
    )


@dataclass
class PooledOdometry:
    """Devkit-style pooling: one mean over the segments of all sequences together."""

    t_rel_percent: float | None
    r_rel_deg_per_100m: float | None
    num_segments: int
    lengths: list[float]
    per_length: list[dict]
    sequences: dict[str, dict]
    reason: str | None = None

    def to_dict(self) -> dict:
        return {"t_rel_percent": self.t_rel_percent, "r_rel_deg_per_100m": self.r_rel_deg_per_100m,
                "num_segments": self.num_segments, "lengths": list(self.lengths),
                "per_length": [dict(p) for p in self.per_length], "sequences": dict(self.sequences),
                "reason": self.reason}


def pool_sequences(results: Mapping[str, OdometryMetrics]) -> PooledOdometry:
    """Pool several sequences the devkit way: all their segments in one mean (a long sequence
    counts more than a short one). All results must use the same lengths and step."""
    if not results:
        raise ValueError("pool_sequences needs at least one sequence")
    items = list(results.items())
    lengths, step = items[0][1].lengths, items[0][1].step
    for name, m in items:
        if m.segments is None:
            raise ValueError(f"sequence {name}: metrics carry no segments (use evaluate_odometry's result)")
        if list(m.lengths) != list(lengths) or m.step != step:
            raise ValueError(f"sequence {name}: lengths/step {m.lengths}/{m.step} differ from "
                             f"{lengths}/{step}; pool only like with like")
    segments = SegmentErrors.concatenate([m.segments for _, m in items])
    t_rel, r_rel, per_length = _drift_summary(segments, lengths)
    sequences = {name: {"t_rel_percent": m.t_rel_percent, "r_rel_deg_per_100m": m.r_rel_deg_per_100m,
                        "num_segments": m.num_segments, "ate_rmse_m": m.ate_rmse_m} for name, m in items}
    reason = None if len(segments) else "no segment fits in any sequence"
    return PooledOdometry(t_rel, r_rel, len(segments), list(lengths), per_length, sequences, reason)
