"""A sequence's pairs on several forked processes (``egomotion.odometry.processes``): the same motions as one process,
errors in sequence order, unreadable frames bridged across a chunk boundary, cancellation, fallbacks."""
from __future__ import annotations

import shutil
import time

import numpy as np
import pytest

from egomotion.data.kitti import open_kitti_sequence
from egomotion.estimator_options import EstimatorOptions
from egomotion.images import ImageError
from egomotion.guide import PairGuide
from egomotion.odometry import Cancelled, SequenceOdometry, estimate_sequence, usable_processes

from motion_support import assert_same_motions


def _copy(sample_root, tmp_path, frames: int):
    seq_dir = tmp_path / "sequences" / "06"
    for cam in ("image_0", "image_1"):
        (seq_dir / cam).mkdir(parents=True)
        for i in range(frames):
            shutil.copy(sample_root / "sequences/06" / cam / f"{i:06d}.png", seq_dir / cam / f"{i:06d}.png")
    shutil.copy(sample_root / "sequences/06/calib.txt", seq_dir / "calib.txt")
    return seq_dir


@pytest.fixture(scope="module")
def estimator():
    """Every pair on its own (no motion prior): then a split run gives exactly one process's motions."""
    return EstimatorOptions(motion_prior=False).build()


def test_processes_give_the_motions_of_one_process_in_order(sample_root, estimator):
    sequence = open_kitti_sequence(sample_root, "06").truncated(10)
    seen: list[int] = []
    split = estimate_sequence(sequence, estimator, progress=lambda done, total, m: seen.append(done), processes=3)
    assert_same_motions(split, estimate_sequence(sequence, estimator, processes=1))
    assert seen == list(range(1, 10))  # one call a motion, counted across the processes


def test_with_a_motion_prior_the_chunks_start_where_the_prior_chain_restarts(sample_root):
    """With the default motion prior (each pair's flow guided by the pair before), the chunks are cut where the
    chain restarts anyway (every ``motion_prior_block`` frames), so the motions are exactly one process's."""
    sequence = open_kitti_sequence(sample_root, "06").truncated(20)
    estimator = EstimatorOptions().build()
    assert estimator.uses_motion_prior and estimator.config.motion_prior_block == 8
    split = estimate_sequence(sequence, estimator, processes=2)  # chunks 0-8 and 8-19
    assert_same_motions(split, estimate_sequence(sequence, estimator, processes=1))
    frames = [sequence.frame(i) for i in (7, 8, 9)]
    guided = estimator.step(frames[1].left, frames[1].right, frames[2].left, sequence.camera,
                            guide=PairGuide(prior=split[7].pose))
    assert not np.array_equal(guided.pose, split[8].pose)  # pair 8 starts a block: it had no prior
    odometry = SequenceOdometry(estimator)
    odometry.record(7, 8, split[7])
    assert odometry.guide(8, 9).prior is None and odometry.guide(8, 9).restart_fallback is not None


def test_after_a_skipped_frame_the_bridging_motion_guides_nothing(sample_root, tmp_path):
    """Frame 4 unreadable: pair (3, 5) bridges it, and its two-frame motion is no guess for the one-frame pair
    (5, 6), which is estimated on its own; pair (6, 7) is guided by (5, 6) again."""
    seq_dir = _copy(sample_root, tmp_path, frames=8)
    path = seq_dir / "image_0" / "000004.png"
    path.write_bytes(path.read_bytes()[:1000])
    sequence = open_kitti_sequence(tmp_path, "06")
    sequence.skip_unreadable = True
    estimator = EstimatorOptions().build()
    motions = estimate_sequence(sequence, estimator, processes=1)
    assert [m.status for m in motions] == ["ok"] * 3 + ["no_estimate"] + ["ok"] * 3
    frames = {i: sequence.frame(i) for i in (5, 6, 7)}
    alone = estimator.step(frames[5].left, frames[5].right, frames[6].left, sequence.camera)
    np.testing.assert_array_equal(motions[5].pose, alone.pose)
    guided = estimator.step(frames[6].left, frames[6].right, frames[7].left, sequence.camera,
                            guide=PairGuide(prior=alone.pose))
    np.testing.assert_array_equal(motions[6].pose, guided.pose)


def test_an_unreadable_frame_raises_the_first_error_in_sequence_order(sample_root, tmp_path, estimator):
    """Two bad frames in different chunks: the earlier one is raised, naming its file, as one process would."""
    seq_dir = _copy(sample_root, tmp_path, frames=9)
    (seq_dir / "image_1" / "000002.png").write_bytes(b"not a png")
    (seq_dir / "image_0" / "000007.png").write_bytes(b"not a png")
    with pytest.raises(ImageError, match="image_1/000002.png"):
        estimate_sequence(open_kitti_sequence(tmp_path, "06"), estimator, processes=2)


def test_skipped_frame_at_a_chunk_boundary_is_bridged_as_in_one_process(sample_root, tmp_path, estimator):
    """Frames 0-8 in two chunks (0-4, 4-8); frame 4, the shared one, and 5 unreadable: the second chunk pairs
    frame 6 with frame 3 from the first chunk's range, exactly as a single process does."""
    seq_dir = _copy(sample_root, tmp_path, frames=9)
    for index in (4, 5):
        path = seq_dir / "image_0" / f"{index:06d}.png"
        path.write_bytes(path.read_bytes()[:1000])

    def run(processes: int):
        sequence = open_kitti_sequence(tmp_path, "06")
        sequence.skip_unreadable = True
        return sequence, estimate_sequence(sequence, estimator, processes=processes)

    split_sequence, split = run(2)
    single_sequence, single = run(1)
    assert_same_motions(split, single)
    assert [m.status for m in split] == ["ok"] * 3 + ["no_estimate"] * 2 + ["ok"] * 3
    assert sorted(split_sequence.unreadable) == sorted(single_sequence.unreadable) == [4, 5]
    assert "image_0/000004.png" in split[3].reason


def test_cancel_stops_the_processes(sample_root, estimator):
    sequence = open_kitti_sequence(sample_root, "06")
    started = time.perf_counter()
    calls = []

    def cancel() -> bool:
        calls.append(1)
        return len(calls) > 1

    with pytest.raises(Cancelled):
        estimate_sequence(sequence, estimator, should_cancel=cancel, processes=2)
    assert time.perf_counter() - started < 10.0


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    import torch

    from egomotion.models import NetworkConfig, Networks, save_checkpoint

    path = tmp_path_factory.mktemp("learned") / "m.ckpt"
    torch.manual_seed(0)
    save_checkpoint(path, Networks.build(NetworkConfig(image_channels=1)))
    return path


def test_learned_front_end_on_onnxruntime_is_split_with_new_sessions(sample_root, checkpoint):
    """Each child opens its own onnxruntime sessions (the parent's thread pools are not in the child)."""
    learned = EstimatorOptions(frontend="learned", checkpoint=str(checkpoint)).build()
    sequence = open_kitti_sequence(sample_root, "06").truncated(7)
    assert usable_processes(learned, 2, pairs=6) == 2
    split = estimate_sequence(sequence, learned, processes=2)
    single = estimate_sequence(sequence, learned, processes=1)
    assert [m.status for m in split] == ["ok"] * 6
    for a, b in zip(split, single):  # one onnxruntime thread a child against two: the same float32 rounding here
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-9)


def test_only_fork_safe_front_ends_are_split(checkpoint, estimator):
    from egomotion.estimator import Estimator
    from egomotion.frontends.learned import LearnedFrontend

    on_torch = Estimator(LearnedFrontend(checkpoint, runtime="torch"))
    assert usable_processes(on_torch, 4, pairs=100) == 1  # CUDA contexts and OpenMP pools do not survive a fork
    assert usable_processes(estimator, 4, pairs=100) == 4
    assert usable_processes(estimator, 4, pairs=5) == 2  # at least two pairs a process
    assert usable_processes(estimator, 1, pairs=100) == 1


def test_default_is_one_process_per_core_up_to_a_cap(monkeypatch):
    import egomotion.odometry.processes as parallel

    monkeypatch.setattr(parallel, "available_cores", lambda: 2)
    assert parallel.default_processes() == 2
    monkeypatch.setattr(parallel, "available_cores", lambda: 64)
    assert parallel.default_processes() == parallel.MAX_DEFAULT_PROCESSES == 8


def test_cli_rejects_a_bad_process_count(sample_root, tmp_path, capsys):
    from egomotion.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--data", str(sample_root), "--sequence", "06", "--out", str(tmp_path / "o"), "--processes", "0"])
    assert exit_info.value.code == 2
    assert "--processes: must be a whole number >= 1, got '0'" in capsys.readouterr().err


def test_a_child_that_dies_is_reported_naming_its_frames(sample_root):
    """A child killed mid-chunk (here it exits at once) gives an error naming its frames and exit code."""
    import os

    from egomotion.estimator import Estimator
    from egomotion.frontends.classical import ClassicalFrontend

    class DyingFrontend(ClassicalFrontend):
        def predict(self, *args, **kwargs):
            os._exit(7)

    sequence = open_kitti_sequence(sample_root, "06").truncated(17)  # chunks 0-8 and 8-16 (motion prior blocks)
    with pytest.raises(RuntimeError, match=r"frames 0-8 ended unexpectedly \(exit code 7\)"):
        estimate_sequence(sequence, Estimator(DyingFrontend()), processes=2)


@pytest.mark.parametrize("processes", [1, 2])
def test_a_run_keeps_the_maps_only_where_asked_and_progress_sees_them_all(sample_root, tmp_path, processes):
    """A whole KITTI sequence's maps (~3 MB a pair at native size) would not fit in memory: run_sequence keeps them
    for its overlays and ``keep_maps`` only, after ``progress`` (where the service saves them) has seen each whole;
    with the motion prior the poses are those of a run that keeps everything."""
    from egomotion.pipeline import overlay_positions, run_sequence

    sequence = open_kitti_sequence(sample_root, "06").truncated(18)
    estimator = EstimatorOptions().build()
    whole: dict[bytes, np.ndarray] = {}  # by pose: with processes the motions arrive as their chunks interleave

    def progress(done, total, motion):
        assert motion.inlier_mask is not None and motion.depth is not None and motion.valid_mask is not None
        whole[motion.pose.tobytes()] = motion.inlier_mask.copy()

    result = run_sequence(sequence, estimator, tmp_path / "run", overlays=2, keep_maps=[5], progress=progress,
                          processes=processes)
    kept = {0, 5, 16}
    assert overlay_positions(17, 2) == [0, 16]
    assert {k for k, m in enumerate(result.motions) if m.depth is not None} == kept
    for k, motion in enumerate(result.motions):
        maps = (motion.inlier_mask, motion.depth, motion.valid_mask)
        assert all(m is not None for m in maps) if k in kept else all(m is None for m in maps)
        if k in kept:
            np.testing.assert_array_equal(motion.inlier_mask, whole[motion.pose.tobytes()])
    assert len(whole) == 17
    with pytest.raises(ValueError, match="maps were dropped"):
        result.motions[1].judged_mask()
    everything = estimate_sequence(sequence, estimator, processes=1)
    assert all(m.depth is not None for m in everything)  # estimate_sequence keeps all unless told otherwise
    for a, b in zip(result.motions, everything):
        np.testing.assert_array_equal(a.pose, b.pose)
    assert sorted(p.name for p in (tmp_path / "run").glob("inliers_*.png")) == ["inliers_000000.png",
                                                                               "inliers_000016.png"]


def test_without_progress_maps_the_processes_send_only_the_kept_maps(sample_root, tmp_path):
    """``progress_maps=False`` (egomotion run's bar): a motion whose maps the run drops crosses no process with
    them; the kept ones arrive whole, and the poses are those of a run that sends everything."""
    from egomotion.pipeline import run_sequence

    sequence = open_kitti_sequence(sample_root, "06").truncated(18)
    estimator = EstimatorOptions().build()
    seen: dict[int, bool] = {}

    def progress(done, total, motion):
        seen[len(seen)] = motion.depth is not None

    lean = run_sequence(sequence, estimator, tmp_path / "lean", overlays=2, keep_maps=[5], progress=progress,
                        processes=2, progress_maps=False)
    full = run_sequence(sequence, estimator, tmp_path / "full", overlays=2, keep_maps=[5], processes=2)
    assert sum(seen.values()) == 3 and len(seen) == 17  # progress saw maps for the three kept motions only
    assert [m.depth is not None for m in lean.motions] == [m.depth is not None for m in full.motions]
    for a, b in zip(lean.motions, full.motions):
        np.testing.assert_array_equal(a.pose, b.pose)
        if a.inlier_mask is not None:
            np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)


def _write_synthetic(tmp_path, frames) -> None:
    """``frames`` (egomotion.data.synthetic renders) as KITTI sequence 00: grey PNGs and a calib.txt."""
    import cv2

    seq_dir = tmp_path / "sequences" / "00"
    for cam, image in (("image_0", "left"), ("image_1", "right")):
        (seq_dir / cam).mkdir(parents=True)
        for i, frame in enumerate(frames):
            cv2.imwrite(str(seq_dir / cam / f"{i:06d}.png"), getattr(frame, image))
    c = frames[0].camera
    rows = {"P0": [c.fx, 0, c.cx, 0, 0, c.fy, c.cy, 0, 0, 0, 1, 0],
            "P1": [c.fx, 0, c.cx, -c.fx * c.baseline, 0, c.fy, c.cy, 0, 0, 0, 1, 0]}
    (seq_dir / "calib.txt").write_text("".join(f"{k}: {' '.join(f'{v:.12e}' for v in r)}\n" for k, r in rows.items()))


def test_a_chunk_whose_restart_falls_back_on_the_previous_motion_first_estimates_that_motions_chain(tmp_path):
    """The synthetic lead vehicle (tests/odometry/test_motion_prior.py): the restart at frame 8, where the two processes'
    chunks meet, finds no sparse pose, so one process guides it by pair 7's motion. The second chunk has no pair 7 of
    its own: it estimates pairs 0-7 first without sending them (``warm_start_position``), and the split run gives
    one process's motions exactly, the rig's at the restart."""
    from egomotion.data.synthetic import make_following_scene, render_sequence
    from egomotion.odometry import warm_start_position

    frames = render_sequence(18, 448, 128, seed=1, scene=make_following_scene(1, weave=0.2))
    _write_synthetic(tmp_path, frames)
    sequence = open_kitti_sequence(tmp_path, "00")
    estimator = EstimatorOptions(size="native").build()  # the renders are at the processing size
    assert not estimator.guides_itself(frames[8].left, frames[8].right, frames[9].left, sequence.camera)
    assert warm_start_position(sequence, estimator, 8) == 0 and warm_start_position(sequence, estimator, 16) == 16
    single = estimate_sequence(sequence, estimator, processes=1)
    assert np.linalg.norm(single[8].pose[:3, 3] - frames[8].pose[:3, 3]) < 0.05  # the fallback: the rig's motion
    assert_same_motions(estimate_sequence(sequence, estimator, processes=2), single)  # chunks 0-8 and 8-17
