"""Odometry metrics: published reference values, agreement with evo, and hand-built cases."""
from __future__ import annotations

import io
import json
import math
import zipfile

import numpy as np
import pytest

from egomotion.evaluation.odometry import (
    KITTI_LENGTHS,
    evaluate_odometry,
    pool_sequences,
    relative_pose_error,
)
from egomotion.poses import accumulate, read_kitti_pose_indices, read_kitti_poses

REL = 1e-3  # required agreement with published values

# kitti-odom-eval README screenshot (run_eg.jpeg), `eval_odom.py --result result/example_0/ --align 7dof`,
# transcribed in kitti_odom_metric_reference/PROVENANCE.md: t_err %, r_err deg/100 m, ATE m, RPE m, RPE deg.
KITTI_ODOM_EVAL_PUBLISHED = {
    "09": (2.884112511407129, 0.24905618674615418, 8.38661922878607, 0.34341307706920193, 0.0633886066529585),
    "10": (3.297839536933298, 0.3045899519453301, 6.630158107185018, 0.04735256371856307, 0.06626406473816236),
}


@pytest.fixture(scope="module")
def reference(shared_data):
    return shared_data / "kitti_odom_metric_reference"


@pytest.fixture(scope="module")
def kitti00(reference):
    gt = read_kitti_poses(reference / "gt_poses/00.txt")
    est = {name: read_kitti_poses(reference / f"evo_test_data/KITTI_00_{name}.txt") for name in ("ORB", "SPTAM")}
    return gt, est


def _evo_result(reference, name: str) -> tuple[dict, np.ndarray]:
    with zipfile.ZipFile(reference / "evo_test_data/res_files" / f"{name}.zip") as archive:
        stats = json.loads(archive.read("stats.json"))
        errors = np.load(io.BytesIO(archive.read("error_array.npz")))
    return stats, errors


# --------------------------------------------------------------------------- published reference values

@pytest.mark.parametrize("seq", ["09", "10"])
def test_reproduces_kitti_odom_eval_example_0_with_7dof_alignment(reference, seq):
    path = reference / "kitti_odom_eval_examples/example_0" / f"{seq}.txt"
    gt = read_kitti_poses(reference / "gt_poses" / f"{seq}.txt")
    est, frames = read_kitti_poses(path), read_kitti_pose_indices(path)
    assert frames is not None and frames[0] > 0  # the estimate skips the first frames

    m = evaluate_odometry(gt, est, lengths=KITTI_LENGTHS, step=10, align="sim3", est_frames=frames)

    t_err, r_err, ate, rpe_t, rpe_r = KITTI_ODOM_EVAL_PUBLISHED[seq]
    assert m.t_rel_percent == pytest.approx(t_err, rel=REL)
    assert m.r_rel_deg_per_100m == pytest.approx(r_err, rel=REL)
    assert m.ate_rmse_m == pytest.approx(ate, rel=REL)
    assert m.rpe_trans_mean_m == pytest.approx(rpe_t, rel=REL)  # that toolbox reports the mean RPE
    assert m.rpe_rot_mean_deg == pytest.approx(rpe_r, rel=REL)
    assert m.num_segments > 100 and m.align == "sim3"
    # segments start on ground-truth frames 0, 10, 20, ... that the estimate has
    assert np.all(m.segments.first_frame % 10 == 0) and m.segments.first_frame.min() >= frames[0]


@pytest.mark.parametrize("name,archive", [("ORB", "orb_ape"), ("SPTAM", "sptam_ape")])
def test_reproduces_evo_saved_ape_with_se3_umeyama(reference, kitti00, name, archive):
    gt, est = kitti00
    stats, errors = _evo_result(reference, archive)
    m = evaluate_odometry(gt, est[name], lengths=KITTI_LENGTHS, align="se3")
    assert m.ate.count == errors.size == len(gt)
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert getattr(m.ate, key) == pytest.approx(stats[key], rel=REL), key
    assert m.ate_rmse_m == pytest.approx(stats["rmse"], rel=REL)


@pytest.mark.parametrize("name,archive", [("ORB", "orb_rpe"), ("SPTAM", "sptam_rpe")])
def test_reproduces_evo_2018_saved_rpe_delta_10_m(reference, kitti00, name, archive):
    """Consecutive pairs every 10 m of the estimate's path, no alignment; evo's 2018 pairs start
    where the path first reaches 10 m (start_at_first=False)."""
    gt, est = kitti00
    stats, errors = _evo_result(reference, archive)
    trans, _, pairs = relative_pose_error(gt, est[name], delta=10, unit="m", pairs_from="est", start_at_first=False)
    assert len(pairs) == errors.size
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert getattr(trans, key) == pytest.approx(stats[key], rel=REL), key


# ------------------------------------------------------------------------ agreement with installed evo

def _evo_paths(gt: np.ndarray, est: np.ndarray):
    from evo.core.trajectory import PosePath3D

    return PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(est))


@pytest.mark.parametrize("align,correct_scale", [("se3", False), ("sim3", True)])
def test_ate_agrees_with_evo_ape(kitti00, align, correct_scale):
    from evo.core import metrics

    gt, est = kitti00
    ref, traj = _evo_paths(gt, est["SPTAM"])
    traj.align(ref, correct_scale=correct_scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, traj))
    ours = evaluate_odometry(gt, est["SPTAM"], lengths=KITTI_LENGTHS, align=align).ate
    for key, value in ape.get_all_statistics().items():
        if key != "sse":
            assert getattr(ours, key) == pytest.approx(float(value), rel=1e-6), key


def _orthonormalized(poses: np.ndarray) -> np.ndarray:
    out = poses.copy()
    u, _, vt = np.linalg.svd(poses[:, :3, :3])
    out[:, :3, :3] = u @ vt
    return out


@pytest.mark.parametrize("delta,unit", [(1, "frames"), (10, "m")])
def test_rpe_agrees_with_evo_rpe(kitti00, delta, unit):
    """Translation on the raw files; rotation on orthonormalised poses, because KITTI's 6-digit
    rotations are orthonormal only to ~1e-7 and evo (SO(3) log) and the devkit (acos of the trace
    of the general-inverse product) read that noise differently at ~0.05 deg per-frame angles."""
    from evo.core import metrics

    gt, est = kitti00
    evo_unit = metrics.Unit.frames if unit == "frames" else metrics.Unit.meters
    for relation, poses_gt, poses_est, index in (
        (metrics.PoseRelation.translation_part, gt, est["ORB"], 0),
        (metrics.PoseRelation.rotation_angle_deg, _orthonormalized(gt), _orthonormalized(est["ORB"]), 1),
    ):
        rpe = metrics.RPE(relation, delta=delta, delta_unit=evo_unit, all_pairs=False)
        rpe.process_data(_evo_paths(poses_gt, poses_est))
        ours = relative_pose_error(poses_gt, poses_est, delta=delta, unit=unit, pairs_from="est")
        assert ours[index].count == len(rpe.error)
        for key, value in rpe.get_all_statistics().items():
            if key not in ("sse", "min"):
                assert getattr(ours[index], key) == pytest.approx(float(value), rel=1e-5), (relation, key)
        assert ours[index].min == pytest.approx(float(rpe.get_statistic(metrics.StatisticsType.min)), abs=1e-6)


def test_consecutive_rpe_of_evaluate_odometry_matches_evo_per_frame(kitti00):
    from evo.core import metrics

    gt, est = kitti00
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames)
    rpe.process_data(_evo_paths(gt, est["ORB"]))
    m = evaluate_odometry(gt, est["ORB"], lengths=KITTI_LENGTHS)
    assert m.rpe_pairs == len(rpe.error) == len(gt) - 1
    assert m.rpe_trans_rmse_m == pytest.approx(float(rpe.get_statistic(metrics.StatisticsType.rmse)), rel=1e-5)


# ------------------------------------------------------------------------------ hand-constructed cases

def _straight(num: int, spacing: float) -> np.ndarray:
    """Ground truth driving straight ahead (+z) ``spacing`` metres a frame."""
    poses = np.tile(np.eye(4), (num, 1, 1))
    poses[:, 2, 3] = spacing * np.arange(num)
    return poses


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _expected_segments(num: int, spacing: float, lengths, step: int = 10):
    """(start, frames spanned, length) of the devkit's segments on a straight, evenly spaced path:
    the end is the first frame strictly beyond start + length."""
    out = []
    for start in range(0, num, step):
        for length in lengths:
            k = math.floor(length / spacing + 1e-9) + 1
            if start + k < num:
                out.append((start, k, length))
    return out


def test_identity_estimate_on_straight_gt_misses_all_motion():
    spacing, lengths = 0.7, (10, 20, 30)
    gt = _straight(101, spacing)
    m = evaluate_odometry(gt, np.tile(np.eye(4), (101, 1, 1)), lengths=lengths)
    expected = _expected_segments(101, spacing, lengths)
    assert m.num_segments == len(expected)
    # the whole ground-truth motion of each segment is missing: t_err = distance / length
    assert m.t_rel_percent == pytest.approx(100 * np.mean([k * spacing / L for _, k, L in expected]), rel=1e-12)
    assert 100 <= m.t_rel_percent < 100 * (1 + spacing / 10)
    assert m.r_rel_deg_per_100m == pytest.approx(0.0, abs=1e-9)
    assert [p["count"] for p in m.per_length] == [sum(L == length for *_, L in expected) for length in lengths]
    assert m.end_point_drift_m == pytest.approx(100 * spacing)
    assert m.end_point_drift_percent == pytest.approx(100.0)
    assert m.path_length_m == pytest.approx(100 * spacing)
    assert m.path_length_ratio == pytest.approx(0.0, abs=1e-12)  # an estimate that never moved


def test_constant_one_percent_scale_error_gives_one_percent():
    rng = np.random.default_rng(3)
    # a curving path with rotations: est has the same rotations and every translation 1 % longer
    rel = []
    for _ in range(300):
        pose = np.eye(4)
        pose[:3, :3] = _rot_y(rng.normal(0, 0.01))
        pose[:3, 3] = [rng.normal(0, 0.02), 0.0, 0.25]
        rel.append(pose)
    gt = accumulate(rel)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    m = evaluate_odometry(gt, est, lengths=(10, 20, 40))
    # per segment the error is 1 % of the chord; chords are a hair longer than the nominal length
    assert m.t_rel_percent == pytest.approx(1.0, rel=0.03)
    chords = np.linalg.norm(gt[m.segments.last_frame, :3, 3] - gt[m.segments.first_frame, :3, 3], axis=1)
    assert m.t_rel_percent == pytest.approx(np.mean(chords / m.segments.length), rel=1e-9)
    assert m.r_rel_deg_per_100m == pytest.approx(0.0, abs=1e-6)
    assert m.path_length_ratio == pytest.approx(1.01, rel=1e-9)
    assert m.to_dict()["path_length_ratio"] == m.path_length_ratio
    # with frames missing from the estimate both paths are measured over the frames present (on this curving
    # path the chords over the gaps are shorter than the ground truth's full path)
    present = np.arange(0, 300, 3)
    part = evaluate_odometry(gt, est[present], lengths=(10, 20, 40), est_frames=present)
    assert part.path_length_ratio == pytest.approx(1.01, rel=1e-9)
    # a similarity alignment removes the scale error and reports it
    aligned = evaluate_odometry(gt, est, lengths=(10, 20, 40), align="sim3")
    assert aligned.align_scale == pytest.approx(1 / 1.01, rel=1e-9)
    assert aligned.path_length_ratio == pytest.approx(1.0, rel=1e-9)
    assert aligned.t_rel_percent == pytest.approx(0.0, abs=1e-7)
    assert aligned.ate_rmse_m == pytest.approx(0.0, abs=1e-9)


def test_straight_scale_error_ate_and_end_point_drift():
    gt = _straight(81, 0.5)
    est = gt.copy()
    est[:, 2, 3] *= 1.01
    m = evaluate_odometry(gt, est, lengths=(10,))
    z = gt[:, 2, 3]
    assert m.ate_rmse_m == pytest.approx(0.01 * np.sqrt(np.mean(z ** 2)), rel=1e-9)
    assert m.end_point_drift_m == pytest.approx(0.4, rel=1e-9)
    assert m.end_point_drift_percent == pytest.approx(1.0, rel=1e-9)


def test_known_yaw_drift_gives_expected_r_rel():
    spacing, yaw, lengths = 0.8, 1e-3, (10, 20, 30, 40)
    gt = _straight(201, spacing)
    step = np.eye(4)
    step[:3, :3], step[:3, 3] = _rot_y(yaw), [0.0, 0.0, spacing]
    est = accumulate([step] * 200)
    m = evaluate_odometry(gt, est, lengths=lengths)
    expected = _expected_segments(201, spacing, lengths)
    assert m.num_segments == len(expected)
    expected_deg = np.mean([math.degrees(k * yaw) / L * 100 for _, k, L in expected])
    assert m.r_rel_deg_per_100m == pytest.approx(expected_deg, rel=1e-6)
    for entry, length in zip(m.per_length, lengths):
        ks = [k for _, k, L in expected if L == length]
        assert entry["r_rel_deg_per_100m"] == pytest.approx(math.degrees(ks[0] * yaw) / length * 100, rel=1e-6)
    assert m.rpe_rot_rmse_deg == pytest.approx(math.degrees(yaw), rel=1e-6)


def test_rigidly_moved_estimate_is_perfect_after_se3_alignment():
    rng = np.random.default_rng(5)
    rel = []
    for _ in range(120):
        pose = np.eye(4)
        pose[:3, :3] = _rot_y(rng.normal(0, 0.02))
        pose[:3, 3] = [0.0, 0.0, 1.0]
        rel.append(pose)
    gt = accumulate(rel)
    offset = np.eye(4)
    offset[:3, :3], offset[:3, 3] = _rot_y(0.7), [3.0, -1.0, 5.0]
    est = offset @ gt
    anchored = evaluate_odometry(gt, est, align="none")
    fitted = evaluate_odometry(gt, est, align="se3")
    assert anchored.t_rel_percent == pytest.approx(0.0, abs=1e-8)
    assert anchored.ate_rmse_m == pytest.approx(0.0, abs=1e-8)  # first frames anchored
    assert fitted.ate_rmse_m == pytest.approx(0.0, abs=1e-8) and fitted.align_scale == 1.0


def test_consecutive_rpe_of_a_constant_lateral_error():
    gt = _straight(30, 1.0)
    step = np.eye(4)
    step[:3, 3] = [0.1, 0.0, 1.0]
    m = evaluate_odometry(gt, accumulate([step] * 29), lengths=(10,))
    assert m.rpe_trans_rmse_m == pytest.approx(0.1, rel=1e-9)
    assert m.rpe_trans_mean_m == pytest.approx(0.1, rel=1e-9)
    assert m.rpe_rot_rmse_deg == pytest.approx(0.0, abs=1e-9)
    assert m.rpe_pairs == 29


def test_too_short_sequence_gives_none_with_a_reason():
    gt = _straight(21, 1.0)  # 20 m
    m = evaluate_odometry(gt, gt, lengths=(50,))
    assert m.t_rel_percent is None and m.r_rel_deg_per_100m is None and m.num_segments == 0
    assert "no segment fits" in m.reason and "20.0 m" in m.reason
    assert m.per_length == [{"length_m": 50.0, "t_rel_percent": None, "r_rel_deg_per_100m": None, "count": 0}]
    text = json.dumps(m.to_dict(), allow_nan=False)  # JSON-able, no NaN
    assert json.loads(text)["ate_rmse_m"] == 0.0


def test_partial_estimate_uses_only_segments_with_both_ends():
    gt = _straight(101, 1.0)
    frames = np.arange(5, 101)
    m = evaluate_odometry(gt, gt[frames], lengths=(10,), est_frames=frames)
    starts = m.segments.first_frame
    assert starts.min() == 10 and np.all(starts % 10 == 0)
    assert m.num_poses == frames.size and m.t_rel_percent == pytest.approx(0.0, abs=1e-12)


def test_pool_sequences_averages_over_all_segments():
    a_gt, b_gt = _straight(101, 1.0), _straight(301, 1.0)
    a = evaluate_odometry(a_gt, np.tile(np.eye(4), (101, 1, 1)), lengths=(10, 20))
    b_est = b_gt.copy()
    b_est[:, 2, 3] *= 1.02
    b = evaluate_odometry(b_gt, b_est, lengths=(10, 20))
    pooled = pool_sequences({"a": a, "b": b})
    assert pooled.num_segments == a.num_segments + b.num_segments
    weighted = (a.t_rel_percent * a.num_segments + b.t_rel_percent * b.num_segments) / pooled.num_segments
    assert pooled.t_rel_percent == pytest.approx(weighted, rel=1e-12)
    assert pooled.t_rel_percent != pytest.approx((a.t_rel_percent + b.t_rel_percent) / 2, rel=1e-3)
    assert set(pooled.sequences) == {"a", "b"}
    json.dumps(pooled.to_dict(), allow_nan=False)
    with pytest.raises(ValueError, match="lengths"):
        pool_sequences({"a": a, "c": evaluate_odometry(a_gt, a_gt, lengths=(10,))})


@pytest.mark.parametrize("kwargs,est_change,match", [
    ({}, lambda e: e[:-1], "gt has 21 poses but est has 20"),
    ({}, lambda e: np.where(np.arange(21)[:, None, None] == 7, np.nan, e), "est: pose 7 has NaN"),
    ({}, lambda e: e[:, :2, :], "shape"),
    ({"align": "affine"}, lambda e: e, "align must be one of"),
    ({"step": 0}, lambda e: e, "step"),
    ({"lengths": (10, -5)}, lambda e: e, "lengths"),
    ({"est_frames": [3, 2, 4]}, lambda e: e[:3], "strictly increasing"),
])
def test_bad_input_raises_clear_value_error(kwargs, est_change, match):
    gt = _straight(21, 1.0)
    with pytest.raises(ValueError, match=match):
        evaluate_odometry(gt, est_change(gt.copy()), **kwargs)


def test_nan_in_ground_truth_is_named():
    gt = _straight(21, 1.0)
    bad = gt.copy()
    bad[3, 0, 3] = np.inf
    with pytest.raises(ValueError, match="gt: pose 3"):
        evaluate_odometry(bad, gt)


def test_sim3_of_a_motionless_estimate_is_refused():
    gt = _straight(21, 1.0)
    with pytest.raises(ValueError, match="do not move"):
        evaluate_odometry(gt, np.tile(np.eye(4), (21, 1, 1)), align="sim3")


def test_auto_lengths_are_the_devkits_on_a_long_path_and_ours_on_an_extract():
    from egomotion.evaluation.odometry import (AUTO_KITTI_MIN_PATH_M, DEFAULT_LENGTHS, KITTI_LENGTHS,
                                               resolve_lengths)

    long_path, extract = _straight(301, 1.0), _straight(61, 1.0)  # 300 m and 60 m
    assert resolve_lengths("auto", long_path) == KITTI_LENGTHS
    assert resolve_lengths("auto", extract) == DEFAULT_LENGTHS
    assert resolve_lengths("auto", _straight(201, AUTO_KITTI_MIN_PATH_M / 200)) == KITTI_LENGTHS  # the bound counts
    assert resolve_lengths(" KITTI ", extract) == KITTI_LENGTHS and resolve_lengths("ours", long_path) == DEFAULT_LENGTHS
    assert resolve_lengths([5, 15], extract) == (5.0, 15.0)
    with pytest.raises(ValueError, match="auto, kitti, ours"):
        resolve_lengths("devkit", extract)
    with pytest.raises(ValueError, match="positive"):
        resolve_lengths([10, -1], extract)
