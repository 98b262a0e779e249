"""benchmarks.speed's machinery on real processes: alternated runs, what each printed and wrote, the worker's ready."""
from __future__ import annotations

import numpy as np

from benchmarks.speed import OURS, PEER, SAMPLE, Run, alternate, pairwise_ratio, worker_ready_s


def test_alternated_runs_of_ours_and_the_peer_report_rate_cpu_and_poses():
    runs = alternate([OURS, PEER], SAMPLE, "06", "448x128", repeats=1, max_frames=4)
    for name in ("ours", "opencv-peer"):
        (run,) = runs[name]
        assert run.wall_s > 0 and run.cpu_s > 0
        assert run.frames_per_s is not None and run.frames_per_s > 0  # parsed from the summary line
        assert run.poses is not None and run.poses.shape == (4, 4, 4)
        np.testing.assert_allclose(run.poses[0], np.eye(4), atol=1e-12)
        assert 0.5 < np.linalg.norm(run.poses[-1][:3, 3]) < 5.0  # three steps of about a metre each


def test_pairwise_ratio_is_the_median_of_round_ratios():
    ours = [Run(1.0, 1.0, None, None), Run(2.0, 2.0, None, None), Run(1.0, 1.0, None, None)]
    theirs = [Run(3.0, 3.0, None, None), Run(2.0, 2.0, None, None), Run(1.5, 1.5, None, None)]
    assert pairwise_ratio(ours, theirs) == 1.5


def test_the_worker_reports_ready_against_a_router():
    (seconds,) = worker_ready_s(1)
    assert 0 < seconds < 60


def test_the_floor_times_every_stage_it_names_on_real_frames():
    from benchmarks.common import discover_stereo_clips
    from benchmarks.floor import stage_floor

    (clip,) = [c for c in discover_stereo_clips(SAMPLE.parent) if c.sequence == "06"]
    small, native = stage_floor("448x128", clip, pairs=2), stage_floor("native", clip, pairs=2)
    assert set(small) == {"decode", "resize", "disparity", "flow"}
    assert all(small[k] > 0 for k in ("decode", "resize", "disparity", "flow"))
    assert native["disparity"] > small["disparity"]  # SGBM on 620x188 against 448x128: more pixels, more CPU
