"""The Ray executor on a ROS 2 bag: its actors reopen the job's input (``JobInput``: what ``open_input`` needs,
confined and bounded as on the server) and the stitched trajectory is the local run's."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from egomotion.poses import read_tum_poses
from inputs_support import make_clip, write_bag

TRANSLATION_TOL_M = ROTATION_TOL = 1e-6  # as tests/test_service_ray.py: floating-point order between processes


@pytest.mark.slow
def test_ray_actors_reopen_a_bag_and_match_the_local_run(tmp_path: Path, sample_root: Path) -> None:
    pytest.importorskip("ray")
    from egomotion.estimator_options import EstimatorOptions
    from egomotion.pipeline import run_sequence
    from egomotion.settings.service import ServiceSettings
    from service.job_input import JobInput
    from service.ray_executor import disconnect, run_sequence_on_ray

    clip = make_clip(sample_root, tmp_path / "kitti", 11)
    bag = write_bag(clip, tmp_path / "data" / "drive", "mcap")
    source = JobInput.of_job(bag, "drive", tmp_path / "data", 10_000_000)
    assert source.sequence is None  # a bag's record names the bag, which open_input takes no sequence for
    options = EstimatorOptions(size="224x64", hypotheses=30, motion_prior=False)
    sequence = source.open()
    local = run_sequence(sequence, options.build(), tmp_path / "local", overlays=0, plots=False, processes=1)
    settings = ServiceSettings(ray_actors=2, ray_chunk_frames=5, ray_overlap_frames=2, state_dir=tmp_path)
    try:
        remote = run_sequence_on_ray(sequence, source, options, tmp_path / "ray", lengths=(10, 20),
                                     settings=settings)
    finally:
        disconnect()
    assert len(remote.motions) == len(local.motions) == 10  # in three chunks of 5 frames (no metrics: no truth)
    assert np.abs(remote.poses[:, :3, 3] - local.poses[:, :3, 3]).max() <= TRANSLATION_TOL_M
    assert np.abs(remote.poses[:, :3, :3] - local.poses[:, :3, :3]).max() <= ROTATION_TOL
    (times, poses), (local_times, _) = (read_tum_poses(d / "poses.tum") for d in (tmp_path / "ray", tmp_path / "local"))
    np.testing.assert_array_equal(times, local_times)  # the bag's own stamps
    np.testing.assert_allclose(poses, remote.poses, atol=1e-8)
