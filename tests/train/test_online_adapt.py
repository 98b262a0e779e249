"""Online adaptation's pieces (egomotion.train.online): the ring of a stream's recent frames, its held-back split,
the swap decision (photometric test and pose check), and real rounds on the bundled KITTI clip whose pose check
runs on real estimators."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.camera import Camera
from egomotion.data.kitti import open_kitti_sequence
from egomotion.estimator_options import EstimatorOptions
from egomotion.models.default_model import DEFAULT_MODEL_PATH
from egomotion.train.dataset import build_pairs
from egomotion.train.online import (FrameRing, PoseMemo, PoseReferee, RoundCancelled, adapt_round, decide,
                                    judge_probation, memory_source, pose_disagreement, pose_scores, should_swap,
                                    split_held_back)

CAMERA = Camera(fx=700.0, fy=700.0, cx=600.0, cy=180.0, baseline=0.54, width=1200, height=360)


def frame(value: int, camera: Camera = CAMERA) -> tuple[np.ndarray, np.ndarray]:
    left = np.full((camera.height, camera.width), value, np.uint8)
    return left, left + 1


def filled(count: int, capacity: int = 8) -> FrameRing:
    ring = FrameRing(capacity, (448, 128))
    for seq in range(count):
        ring.add(seq, *frame(seq), CAMERA)
    return ring


def test_the_ring_keeps_the_last_frames_at_the_model_size_with_their_camera_scaled():
    ring = filled(11)
    snapshot = ring.snapshot()
    assert ring.full and [f.seq for f in snapshot.frames] == list(range(3, 11))  # bounded: the oldest went
    assert all(f.left.shape == f.right.shape == (128, 448) for f in snapshot.frames)
    assert snapshot.frames[0].left[0, 0] == 3 and snapshot.frames[0].right[0, 0] == 4
    assert snapshot.camera == CAMERA.scaled(448, 128)


def test_a_ring_for_a_grey_model_keeps_grey_images():
    ring = FrameRing(2, (448, 128), grey=True)
    colour = np.zeros((CAMERA.height, CAMERA.width, 3), np.uint8)
    colour[..., 1] = 200
    ring.add(0, colour, colour, CAMERA)
    frame = ring.snapshot().frames[0]
    assert frame.left.shape == (128, 448) and frame.left[0, 0] == frame.right[0, 0] == round(0.587 * 200)


def test_the_ring_counts_the_frames_since_its_last_snapshot_and_restarts_on_a_new_calibration():
    ring = filled(8)
    assert ring.fresh == 8
    ring.snapshot()
    ring.add(8, *frame(8), CAMERA)
    assert ring.fresh == 1 and len(ring) == 8
    other = Camera(fx=710.0, fy=710.0, cx=600.0, cy=180.0, baseline=0.54, width=1200, height=360)
    ring.add(9, *frame(9, other), other)  # no pair spans two calibrations
    assert len(ring) == 1 and ring.fresh == 1 and ring.snapshot().camera == other.scaled(448, 128)


def test_the_held_back_pairs_are_the_most_recent_and_share_no_frame_with_the_trained_ones():
    frames = filled(8).snapshot().frames
    train, held = split_held_back(frames, 3)
    assert [f.seq for f in train] == [0, 1, 2, 3] and [f.seq for f in held] == [4, 5, 6, 7]
    # each part's pairs are its consecutive frames (both time orders), so no held-back pair was trained on
    assert len(build_pairs([memory_source(train, CAMERA)])) == 6
    assert len(build_pairs([memory_source(held, CAMERA)])) == 6
    with pytest.raises(ValueError, match="at least 6 frames"):
        split_held_back(frames[:5], 3)  # 4 held back, 1 left: no pair to train on
    with pytest.raises(ValueError, match="at least one pair"):
        split_held_back(frames, 0)


def test_a_swap_needs_the_held_back_loss_to_fall_by_the_margin():
    assert should_swap(0.100, 0.097, 0.02)  # 3 % lower
    assert not should_swap(0.100, 0.099, 0.02)  # 1 %: noise
    assert should_swap(0.100, 0.098, 0.02)  # exactly the margin
    assert not should_swap(0.100, 0.101, 0.0)  # worse
    assert should_swap(0.100, 0.100, 0.0)  # margin 0: equal is enough
    assert not should_swap(0.100, float("nan"), 0.0) and not should_swap(float("inf"), 0.05, 0.0)


def test_the_decision_swaps_only_when_the_loss_fell_and_the_poses_agree_no_worse_saying_why_it_kept():
    assert decide(0.100, 0.097, 0.02) == ("swapped", None)  # no pose check: the photometric test alone
    assert decide(0.100, 0.099, 0.02, 0.10, 0.05) == ("kept", "photometric")  # better poses cannot save it
    assert decide(0.100, 0.097, 0.02, 0.10, 0.09) == ("swapped", None)
    assert decide(0.100, 0.097, 0.02, 0.10, 0.10) == ("swapped", None)  # no worse is enough
    assert decide(0.100, 0.097, 0.02, 0.10, 0.11) == ("kept", "pose")  # lower loss, worse poses
    assert decide(0.100, 0.097, 0.02, float("nan"), 0.05) == ("kept", "pose_check_failed")
    with pytest.raises(ValueError, match="needs both scores"):
        decide(0.100, 0.097, 0.02, 0.10, None)


def _pose(yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    pose = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    pose[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    pose[:3, 3] = t
    return pose


def test_the_pose_disagreement_is_relative_translation_error_plus_rotation_angle_skipping_unreferenced_pairs():
    reference = [_pose(0.0, (0, 0, 1.0)), _pose(0.01, (0, 0, 2.0)), None, _pose(0.0, (0, 0, 0.01))]
    poses = [_pose(0.0, (0, 0, 1.1)), _pose(0.03, (0, 0, 2.0)), _pose(0.5, (9, 9, 9)), _pose(0.0, (0, 0, 0.02))]
    # 10 % of 1 m; 0.02 rad; skipped; 1 cm of a standing vehicle measured against STILL_M (5 cm), not 1 cm
    assert pose_disagreement(poses, reference) == pytest.approx((0.1 + 0.02 + 0.2) / 3)
    assert pose_disagreement(reference[:2], reference[:2]) == pytest.approx(0.0, abs=1e-7)
    assert np.isnan(pose_disagreement(poses[2:3], [None]))
    with pytest.raises(ValueError, match="2 poses against 1"):
        pose_disagreement(poses[:2], reference[:1])
    with pytest.raises(ValueError, match="4x4"):
        pose_disagreement([np.eye(3)], [np.eye(4)])


FRAMES, HELD_BACK = 8, 3  # 4 frames trained on (6 pairs both ways), the last 3 pairs held back


@pytest.fixture(scope="module")
def snapshot(sample_root):
    from egomotion.models.checkpoint import read_header

    sequence = open_kitti_sequence(sample_root, "06")
    grey = read_header(DEFAULT_MODEL_PATH)["network"].get("image_channels", 3) == 1
    ring = FrameRing(FRAMES, (448, 128), grey)
    for i in range(FRAMES):
        frame = sequence.frame(i)
        ring.add(i, frame.left, frame.right, sequence.camera)
    return ring.snapshot()


def learned_on(checkpoint: str):
    """The stream's learned estimator on other weights (a worker's ``build``)."""
    return EstimatorOptions(frontend="learned", checkpoint=checkpoint, size="448x128", hypotheses=30).build()


def test_a_round_scores_both_weights_poses_against_the_classical_front_end(snapshot, one_torch_thread, tmp_path):
    referee = PoseReferee(learned_on, EstimatorOptions(frontend="classical", size="448x128", hypotheses=30).build())
    # margin -1: the photometric test passes whatever two steps did to the loss, so the pose check decides
    result = adapt_round(snapshot, DEFAULT_MODEL_PATH, tmp_path, HELD_BACK, 1.0, 2, -1.0, referee=referee)
    assert np.isfinite(result.pose_before) and np.isfinite(result.pose_after) and result.error is None
    assert (result.outcome, result.kept_reason) == decide(result.photometric_before, result.photometric_after, -1.0,
                                                          result.pose_before, result.pose_after)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == (["model.ckpt"] if result.outcome == "swapped" else [])  # a refused swap leaves no weights
    assert result.to_dict()["pose_before"] == result.pose_before


def test_new_weights_that_agree_worse_with_the_referee_are_kept_and_deleted(snapshot, one_torch_thread, tmp_path):
    # the referee is the old weights themselves: they agree with it exactly (seeded RANSAC, the same network), so
    # any trained weights agree worse, whatever the photometric loss says
    referee = PoseReferee(learned_on, learned_on(str(DEFAULT_MODEL_PATH)))
    result = adapt_round(snapshot, DEFAULT_MODEL_PATH, tmp_path, HELD_BACK, 1.0, 2, -1.0, referee=referee)
    assert result.pose_before == pytest.approx(0.0, abs=1e-6) and result.pose_after > result.pose_before
    assert (result.outcome, result.kept_reason) == ("kept", "pose")
    assert result.checkpoint is None and result.model_id == result.previous_model_id
    assert list(tmp_path.iterdir()) == []
    # without the pose check the same round swaps
    plain = adapt_round(snapshot, DEFAULT_MODEL_PATH, tmp_path / "plain", HELD_BACK, 1.0, 2, -1.0)
    assert plain.outcome == "swapped" and plain.pose_before is None and plain.kept_reason is None


def test_a_pose_check_that_breaks_keeps_the_old_weights_and_says_why(snapshot, one_torch_thread, tmp_path):
    # a referee that cannot build its learned estimators (no such CUDA device, here or on any one-GPU machine)
    def on_a_missing_gpu(checkpoint: str):
        return EstimatorOptions(frontend="learned", checkpoint=checkpoint, device="cuda:63").build()

    referee = PoseReferee(on_a_missing_gpu, EstimatorOptions(frontend="classical", size="448x128").build())
    result = adapt_round(snapshot, DEFAULT_MODEL_PATH, tmp_path, HELD_BACK, 1.0, 1, -1.0, referee=referee)
    assert (result.outcome, result.kept_reason) == ("kept", "pose_check_failed")
    assert "cuda:63" in result.error and result.pose_before is None and result.pose_after is None
    assert result.checkpoint is None and list(tmp_path.iterdir()) == []


def test_probation_rolls_a_swap_back_when_its_weights_agree_worse_on_the_frames_after_it(snapshot, one_torch_thread,
                                                                                          tmp_path):
    swapped = adapt_round(snapshot, DEFAULT_MODEL_PATH, tmp_path, HELD_BACK, 1.0, 2, -1.0).checkpoint  # two steps
    assert swapped is not None
    # the referee is the weights from before the swap: they agree with it exactly, the swapped ones worse
    before_is_right = PoseReferee(learned_on, learned_on(str(DEFAULT_MODEL_PATH)))
    verdict = judge_probation(before_is_right, str(DEFAULT_MODEL_PATH), swapped, snapshot)
    assert verdict.verdict == "rolled_back"
    assert verdict.pose_previous == pytest.approx(0.0, abs=1e-6) and verdict.pose_swapped > 1e-3
    # and the other way round: the swapped weights are the referee, so the swap passes
    swap_is_right = PoseReferee(learned_on, learned_on(swapped))
    verdict = judge_probation(swap_is_right, str(DEFAULT_MODEL_PATH), swapped, snapshot)
    assert verdict.verdict == "passed" and verdict.pose_swapped == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(RoundCancelled):
        judge_probation(swap_is_right, str(DEFAULT_MODEL_PATH), swapped, snapshot, cancelled=lambda: True)


def test_the_pose_check_after_a_probation_estimates_only_what_the_probation_did_not(snapshot, one_torch_thread,
                                                                                    tmp_path):
    swapped = adapt_round(snapshot, DEFAULT_MODEL_PATH, tmp_path / "swap", HELD_BACK, 1.0, 2, -1.0).checkpoint
    referee = PoseReferee(learned_on, EstimatorOptions(frontend="classical", size="448x128", hypotheses=30).build())
    memo = PoseMemo()
    judge_probation(referee, str(DEFAULT_MODEL_PATH), swapped, snapshot, memo=memo)
    pairs = len(snapshot.frames) - 1
    assert memo.estimated == 3 * pairs  # the classical referee and both weights, every pair of the ring
    # the next round starts from the swapped weights: its pose check reuses their and the referee's estimates of
    # the held-back pairs and estimates only the new weights' (the round folder's model.ckpt is new to the memo)
    result = adapt_round(snapshot, swapped, tmp_path / "round", HELD_BACK, 1.0, 2, -1.0, referee=referee, memo=memo)
    assert memo.estimated == 3 * pairs + HELD_BACK
    fresh = adapt_round(snapshot, swapped, tmp_path / "fresh", HELD_BACK, 1.0, 2, -1.0, referee=referee)
    assert result.pose_before == fresh.pose_before  # the same deterministic estimates, made once
    held = snapshot.frames[-(HELD_BACK + 1):]
    assert pose_scores(referee, swapped, swapped, held, snapshot.camera, memo)[0] == result.pose_before
    assert memo.estimated == 3 * pairs + HELD_BACK
