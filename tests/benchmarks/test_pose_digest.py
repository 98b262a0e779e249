"""``benchmarks.pose_digest --compare``: identical runs pass, a run whose poses moved by one bit or went missing fails
and is named."""
from __future__ import annotations

import numpy as np

from benchmarks.pose_digest import compare, settings


def test_compare_passes_identical_runs_and_names_a_moved_or_missing_one(tmp_path, capsys):
    before, after = tmp_path / "before", tmp_path / "after"
    before.mkdir()
    after.mkdir()
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 2, 3] = 1.1
    for name in ("06_448x128_s1_p1_w0.npy", "06_448x128_s1_p2_w0.npy"):
        np.save(before / name, poses)
        np.save(after / name, poses)
    assert compare(before, after) == 0
    moved = poses.copy()
    moved[1, 2, 3] = np.nextafter(moved[1, 2, 3], 2.0)  # one bit
    np.save(after / "06_448x128_s1_p2_w0.npy", moved)
    np.save(before / "00_native_s4_p1_w0.npy", poses)
    assert compare(before, after) == 1
    out = capsys.readouterr().out
    assert "different or missing: 06_448x128_s1_p2_w0.npy" in out and "00_native_s4_p1_w0.npy" in out
    assert "1 of 3 runs identical" in out
    assert compare(tmp_path / "empty", after) == 1  # nothing recorded is no pass


def test_the_grid_covers_restarts_split_runs_and_the_window():
    grid = settings(quick=False)
    assert {(s, st) for s, st, _, _ in grid} == {(s, st) for s in ("448x128", "native") for st in (1, 4)}
    assert {p for _, _, p, _ in grid} == {1, 2} and all(step == 1 for _, step, _, w in grid if w)
