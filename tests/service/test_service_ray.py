"""Ray executor: chunk planning and stitching, and a local Ray instance matching the local executor."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.ray_executor import Chunk, pair_owners, plan_chunks

# The stitched trajectory uses, for every frame pair, the motion one actor's Estimator computed from the same
# images with the same seeded RANSAC, so it should match the local run exactly; the tolerance only allows for
# floating-point differences between processes (thread counts in torch/OpenCV reductions; Ray runs a 1-CPU
# actor with one torch thread). Measured: 7e-10 m over 20 frames at 448x128.
TRANSLATION_TOL_M = 1e-6
ROTATION_TOL = 1e-6


@pytest.mark.parametrize("frames, chunk, overlap", [(10, 4, 1), (10, 5, 2), (51, 40, 2), (7, 10, 2), (12, 6, 3)])
def test_chunks_cover_every_pair_once(frames: int, chunk: int, overlap: int) -> None:
    chunks = plan_chunks(frames, chunk, overlap)
    assert chunks[0].start == 0 and chunks[-1].stop == frames
    for a, b in zip(chunks, chunks[1:]):
        assert a.stop - b.start == overlap  # neighbours share `overlap` frames
    owners = pair_owners(chunks)
    assert len(owners) == frames - 1
    for pair, k in enumerate(owners):  # each pair comes from a chunk that holds both its frames
        assert chunks[k].start <= pair and pair + 1 < chunks[k].stop
    assert owners == sorted(owners)


@pytest.mark.parametrize("frames, chunk, overlap", [(11, 5, 2), (51, 20, 2), (100, 40, 2), (9, 40, 2), (30, 3, 1)])
def test_chunks_for_the_motion_prior_start_where_its_chain_restarts(frames: int, chunk: int, overlap: int) -> None:
    from egomotion.chunks import plan_chunks_at

    cuts = list(range(0, frames, 8))
    chunks = plan_chunks_at(frames, chunk, overlap, cuts)
    assert chunks[0].start == 0 and chunks[-1].stop == frames
    assert all(c.start in cuts for c in chunks)
    for a, b in zip(chunks, chunks[1:]):
        assert a.stop == b.start + overlap  # each reaches `overlap` frames past the next start
    owners = pair_owners(chunks, at_start=True)
    assert len(owners) == frames - 1 and owners == sorted(owners)
    for pair, k in enumerate(owners):  # a chunk's own pairs run from its start to the next chunk's start
        assert chunks[k].start <= pair and pair + 1 < chunks[k].stop
        assert k + 1 == len(chunks) or pair < chunks[k + 1].start


def test_bad_chunk_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="overlap"):
        plan_chunks(10, 3, 2)
    with pytest.raises(ValueError, match="at least 2 frames"):
        plan_chunks(1, 5, 1)
    assert plan_chunks(2, 5, 1) == [Chunk(0, 2)]


@pytest.mark.slow
def test_local_ray_matches_local_executor(tmp_path: Path, sample_root: Path) -> None:
    pytest.importorskip("ray")
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.estimator_options import EstimatorOptions
    from egomotion.pipeline import run_sequence
    from egomotion.settings.service import ServiceSettings
    from service.job_input import JobInput
    from service.ray_executor import disconnect, run_sequence_on_ray

    # every pair on its own: chunks where the settings put them (the motion prior moves them: the test below)
    options = EstimatorOptions(size="224x64", hypotheses=30, motion_prior=False)
    sequence = open_kitti_sequence(sample_root, "06").truncated(11)
    local = run_sequence(sequence, options.build(), tmp_path / "local", overlays=0, plots=False,
                         keep_maps=range(len(sequence) - 1))

    settings = ServiceSettings(ray_actors=2, ray_chunk_frames=5, ray_overlap_frames=2, state_dir=tmp_path)
    seen: list[int] = []
    frames: dict[int, np.ndarray] = {}  # on_frame's masks by position: every stitched motion, whole, once

    def on_frame(done, total, motion):
        assert done not in frames and total == 10
        frames[done] = motion.inlier_mask

    try:
        remote = run_sequence_on_ray(sequence, JobInput(str(sample_root), "06"), options, tmp_path / "ray",
                                     lengths=(10, 20), settings=settings,
                                     progress=lambda done, total, motion: seen.append(done), on_frame=on_frame)
    finally:
        disconnect()  # stops the local Ray instance and every process it started
    assert len(remote.motions) == len(local.motions) == 10
    assert seen[-1] == 10 and seen == sorted(seen)  # progress by chunk
    assert np.abs(remote.poses[:, :3, 3] - local.poses[:, :3, 3]).max() <= TRANSLATION_TOL_M
    assert np.abs(remote.poses[:, :3, :3] - local.poses[:, :3, :3]).max() <= ROTATION_TOL
    assert [m.status for m in remote.motions] == [m.status for m in local.motions]
    assert sorted(frames) == list(range(1, 11))
    assert all(np.array_equal(frames[k + 1], m.inlier_mask) for k, m in enumerate(local.motions))
    # the driver keeps the maps of the overlays' pairs only (a long sequence's would not fit in memory)
    assert [k for k, m in enumerate(remote.motions) if m.inlier_mask is not None] == [0, 4, 9]
    assert remote.metrics["ray"]["chunks"] == [[0, 5], [3, 8], [6, 11]]
    assert remote.metrics["ray"]["overlap_max_translation_gap_m"] <= TRANSLATION_TOL_M  # chunks agree
    assert {"poses.txt", "motion.csv", "metrics.json", "trajectory.png"} <= set(remote.files)


def _local_and_ray(options, sample_root: Path, tmp_path: Path, frames: int = 19):
    """The sample's first ``frames`` frames run locally in one process and on a local Ray (2 actors, chunks of 8
    frames overlapping by 2): (local, remote) results."""
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.pipeline import run_sequence
    from egomotion.settings.service import ServiceSettings
    from service.job_input import JobInput
    from service.ray_executor import disconnect, run_sequence_on_ray

    sequence = open_kitti_sequence(sample_root, "06").truncated(frames)
    local = run_sequence(sequence, options.build(), tmp_path / "local", overlays=0, plots=False, processes=1)
    settings = ServiceSettings(ray_actors=2, ray_chunk_frames=8, ray_overlap_frames=2, state_dir=tmp_path)
    try:
        remote = run_sequence_on_ray(sequence, JobInput(str(sample_root), "06"), options, tmp_path / "ray",
                                     lengths=(10, 20), settings=settings)
    finally:
        disconnect()
    return local, remote


@pytest.mark.slow
def test_local_ray_matches_the_local_executor_with_the_motion_prior(tmp_path: Path, sample_root: Path) -> None:
    """With the motion prior (the default), chunks start where its chain restarts (every 8 frames), so the
    stitched trajectory is still the local run's."""
    pytest.importorskip("ray")
    from egomotion.estimator_options import EstimatorOptions

    options = EstimatorOptions(size="224x64", hypotheses=30)
    assert options.uses_motion_prior and options.build().uses_motion_prior
    local, remote = _local_and_ray(options, sample_root, tmp_path)
    assert remote.metrics["ray"]["chunks"] == [[0, 10], [8, 18], [16, 19]]
    assert np.abs(remote.poses[:, :3, 3] - local.poses[:, :3, 3]).max() <= TRANSLATION_TOL_M
    assert np.abs(remote.poses[:, :3, :3] - local.poses[:, :3, :3]).max() <= ROTATION_TOL
    assert remote.metrics["ray"]["overlap_max_translation_gap_m"] <= TRANSLATION_TOL_M


@pytest.mark.slow
def test_ray_chunks_reach_far_enough_for_the_window_to_give_the_local_run(tmp_path: Path, sample_root: Path) -> None:
    """With the windowed refinement a pair's pose needs the window's later pairs: each chunk reaches that far."""
    pytest.importorskip("ray")
    from egomotion.estimator_options import EstimatorOptions

    pairs = 3
    local, remote = _local_and_ray(EstimatorOptions(size="224x64", hypotheses=30, window=pairs), sample_root, tmp_path)
    assert remote.metrics["ray"]["chunks"][0] == [0, 8 + pairs]  # the overlap grew from 2 frames to the window's
    np.testing.assert_allclose(remote.poses, local.poses, atol=1e-9)


@pytest.mark.slow
def test_an_adapt_estimate_job_on_ray_adapts_in_the_driver_and_estimates_on_the_actors(tmp_path: Path,
                                                                                      sample_root: Path) -> None:
    """As an adapt job, the adaptation runs whole in the driver; the actors then build the Estimator from the
    adapted checkpoint in the job's own results (the results folder is seen by every node, as uploads need)."""
    pytest.importorskip("ray")
    import torch

    from egomotion.models import NetworkConfig, Networks, load_checkpoint, save_checkpoint
    from egomotion.protocol.jobs import JobOptions
    from egomotion.settings.service import ServiceSettings
    from service.ray_executor import disconnect
    from service.runner import job_paths, run_job

    models = tmp_path / "models"
    models.mkdir()
    torch.manual_seed(0)
    save_checkpoint(models / "tiny.ckpt", Networks.build(NetworkConfig(image_channels=1, input_size=(112, 32),
                                                                       disparity_input="stereo")))
    settings = ServiceSettings(executor="ray", ray_actors=2, ray_chunk_frames=4, ray_overlap_frames=2,
                               state_dir=tmp_path / "state", data_root=sample_root.parent, models_dir=models)
    options = JobOptions(task="adapt-estimate", frontend="learned", checkpoint="tiny.ckpt", adapt_minutes=0.05,
                         max_frames=7, size="224x64", hypotheses=30)
    seen: list[tuple[int, int]] = []
    try:
        results = run_job("ray-adapt", str(sample_root), "06", options, settings,
                          lambda done, total, _motion: seen.append((done, total)), lambda: False)
    finally:
        disconnect()
    adaptation = results["adaptation"]
    assert adaptation["model_id"] != load_checkpoint(models / "tiny.ckpt").model_id
    assert {"poses.txt", "motion.csv", "adapt/model.ckpt"} <= set(results["files"])
    metrics = (job_paths(settings, "ray-adapt").output / "metrics.json").read_text()
    assert adaptation["model_id"] in metrics and '"chunks"' in metrics  # estimated on the actors, with it
    assert seen[0] == (0, 3) and seen[-1] == (6, 6)  # the adaptation's 3 seconds, then the 6 frame pairs
    assert sorted(p.name for p in models.iterdir()) == ["tiny.ckpt"]
