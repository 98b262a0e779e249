"""The wide protocol (benchmarks.wide_protocol, ``--protocol wide`` of benchmarks.odometry and benchmarks.sweep):
its conditions written once and read by every method, pooling across frame steps, the worst condition and the
keep-or-reject rule, end to end on the bundled sample."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from benchmarks.common import REPO, discover_stereo_clips
from benchmarks.wide_protocol import (choose_conditions, conditions_at, keeps, materialise, parse_steps,
                                      pool_conditions, render_size, scene_seeds, seeded_changes, synthetic_clip,
                                      worst_change, worst_condition)
from egomotion.data.conditions import condition_poses
from egomotion.data.kitti import open_kitti_sequence
from egomotion.evaluation.odometry import evaluate_odometry, pool_sequences

SAMPLE_DATA = REPO / "egomotion" / "sample"  # holds kitti/: the bundled 06 extract, found by layout


def _run(module: str, *args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_every_condition_of_a_clip_is_written_once_with_its_own_ground_truth(tmp_path):
    clip = discover_stereo_clips(SAMPLE_DATA)[0]
    conditions = choose_conditions((1, 2, 3))
    played = materialise([("06", clip)], conditions, tmp_path, max_frames=31)
    assert [w.label for w in played] == [f"06 {c.label}" for c in conditions] and len(played) == 12
    source = open_kitti_sequence(clip.root, clip.sequence).truncated(31)
    for wide in played:
        sequence = open_kitti_sequence(wide.clip.root, wide.clip.sequence)
        assert wide.clip.frame_step == wide.condition.frame_step
        assert len(sequence) == len(range(0, 31, wide.condition.frame_step))
        np.testing.assert_allclose(sequence.gt_poses, condition_poses(source.gt_poses, wide.condition,
                                                                      source.camera.baseline), atol=1e-8)
    written = [p for p in tmp_path.rglob("*.png") if not p.is_symlink()]
    assert len(written) == 2 * 31  # the mirrored clip once; every other condition links to its images


def test_conditions_pool_across_frame_steps_and_the_rule_keeps_only_a_change_that_hurts_nothing(sample_root):
    gt = open_kitti_sequence(sample_root, "06").gt_poses
    noisy = gt.copy()
    noisy[:, 0, 3] += np.linspace(0, 1.5, len(gt))  # a sideways drift
    per_condition = {"k1": evaluate_odometry(gt, noisy, step=10), "k2": evaluate_odometry(gt[::2], noisy[::2], step=5)}
    with pytest.raises(ValueError, match="pool only like with like"):
        pool_sequences(per_condition)
    pooled = pool_conditions(per_condition)
    assert pooled.num_segments == sum(m.num_segments for m in per_condition.values())
    low, high = sorted(m.t_rel_percent for m in per_condition.values())
    assert low <= pooled.t_rel_percent <= high
    assert worst_condition({"a": 1.0, "b": 3.0, "c": None}) == ("b", 3.0)
    assert worst_condition({"a": None}) is None
    base = {"a": 2.0, "b": 4.0}
    assert worst_change({"a": 1.0, "b": 4.1}, base) == ("b", pytest.approx(1.025))
    assert keeps(2.9, 3.0, ("b", 1.025))  # pooled better, nothing more than 5 % worse
    assert not keeps(2.9, 3.0, ("b", 1.06))  # one condition 6 % worse
    assert not keeps(3.1, 3.0, ("b", 0.9))  # the pool worse
    assert parse_steps("1, 3") == (1, 3) and render_size("native") == (1241, 376) and render_size("448x128") == (
        448, 128)
    for bad in ("0,1", "a", ""):
        with pytest.raises(ValueError, match="frame steps"):
            parse_steps(bad)
    assert [c.label for c in choose_conditions((2,), "mirrored", "backwards")] == ["k2 mirrored reversed"]
    with pytest.raises(ValueError, match="mirror must be one of"):
        choose_conditions((1,), "sideways")


def test_a_synthetic_scene_is_rendered_once_into_its_cache(tmp_path):
    first = synthetic_clip("turn", (96, 32), frames=4, cache=tmp_path)
    sequence = open_kitti_sequence(first.root, first.sequence)
    assert len(sequence) == 4 and sequence.camera.size == (96, 32) and sequence.gt_poses.shape == (4, 4, 4)
    stamp = (first.root / "poses" / "00.txt").stat().st_mtime_ns
    again = synthetic_clip("turn", (96, 32), frames=4, cache=tmp_path)
    assert again == first and (first.root / "poses" / "00.txt").stat().st_mtime_ns == stamp
    assert [p.name for p in tmp_path.iterdir()] == [first.root.name]  # no half-written folder left behind
    with pytest.raises(ValueError, match="synthetic scene must be one of"):
        synthetic_clip("roundabout", (96, 32), cache=tmp_path)


def test_each_scene_seed_is_another_street_with_a_label_of_its_own(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    conditions = choose_conditions([1], "plain", "forwards")
    written = conditions_at("96x32", [], ["follow"], conditions, tmp_path / "work", synthetic_frames=3,
                            synthetic_seeds=scene_seeds("0, 2"))
    assert [w.label for w in written] == ["synthetic follow k1", "synthetic follow s2 k1"]
    first, second = (open_kitti_sequence(w.clip.root, w.clip.sequence) for w in written)
    assert not np.array_equal(first.gt_poses, second.gt_poses)  # another street, another drive down it
    assert scene_seeds("3,1,3") == [3, 1]
    with pytest.raises(ValueError, match="--synthetic-seeds takes integers >= 0.*'-1'"):
        scene_seeds("0,-1")


def test_the_odometry_benchmark_runs_the_wide_protocol_and_reports_pooled_and_worst(tmp_path):
    out = tmp_path / "wide.json"
    done = _run("benchmarks.odometry", "--protocol", "wide", "--data", str(SAMPLE_DATA), "--sizes", "448x128",
                "--methods", "exact,peer", "--frame-steps", "2", "--max-frames", "21", "--synthetic", "",
                "--processes", "1", "--json", str(out))
    assert done.returncode == 0, done.stderr[-2000:]
    for text in ("wide protocol at 448x128: 4 conditions", "06 k2 mirrored reversed", "pooled", "worst condition"):
        assert text in done.stdout
    report = json.loads(out.read_text())
    assert report["protocol"] == "wide" and len(report["results"]) == 8
    summary = report["summary"]["448x128"]
    for method in ("exact", "peer"):
        rows = {r["condition"]: r["t_rel_percent"] for r in report["results"] if r["method"] == method}
        assert summary[method]["conditions"] == 4 and summary[method]["without_figure"] == []
        assert summary[method]["worst_t_rel_percent"] == max(rows.values())
        assert rows[summary[method]["worst_condition"]] == summary[method]["worst_t_rel_percent"]
        assert min(rows.values()) <= summary[method]["pooled_t_rel_percent"] <= max(rows.values())
    bad = _run("benchmarks.odometry", "--protocol", "wide", "--data", str(SAMPLE_DATA), "--frame-step", "2")
    assert bad.returncode == 2 and "use --frame-steps" in bad.stderr
    bad = _run("benchmarks.odometry", "--protocol", "wide", "--data", str(SAMPLE_DATA), "--synthetic-seeds", "0,x")
    assert bad.returncode == 2 and "--synthetic-seeds takes integers" in bad.stderr


def test_the_sweep_judges_a_setting_on_the_wide_protocol(tmp_path):
    done = _run("benchmarks.sweep", "--protocol", "wide", "--data", str(SAMPLE_DATA), "--size", "448x128",
                "--frame-steps", "3", "--max-frames", "19", "--direction", "forwards", "--synthetic", "",
                "--set", "exact.reselect_rounds=1")
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    assert "2 conditions" in lines[0] and "no condition > 5 % worse" in lines[0]
    setting = next(line for line in lines if line.startswith("exact.reselect_rounds=1"))
    assert setting.split()[-2] in ("keep", "reject")
    assert any(line.startswith("448x128 06 k3 mirrored ") for line in lines)


def test_over_several_seeds_a_condition_is_worse_only_beyond_its_own_seed_noise():
    base = {"steady": [1.00, 1.01, 0.99], "noisy": [0.5, 1.0, 0.6], "lost": [1.0, None, 1.0], "one": [2.0]}
    candidate = {"steady": [1.10, 1.11, 1.09], "noisy": [0.9, 0.55, 0.8], "lost": [1.0, 1.0, 1.0], "one": [2.2]}
    changes = seeded_changes(candidate, base)
    assert set(changes) == {"steady", "noisy", "one"}  # a condition without a figure under some seed is left out
    assert changes["steady"].ratio == pytest.approx(1.1) and changes["steady"].clearly_worse
    # 7 % worse in the mean, but a change of seed alone moves it by more than that
    assert changes["noisy"].ratio == pytest.approx(0.75 / 0.7) and not changes["noisy"].clearly_worse
    assert changes["one"].standard_error == 0.0 and changes["one"].clearly_worse  # one seed: the plain 5 % rule
    assert not seeded_changes({"steady": [1.04, 1.05, 1.03]}, base)["steady"].clearly_worse


def test_the_sweep_runs_each_setting_under_several_seeds_and_writes_them(tmp_path):
    out = tmp_path / "sweep.json"
    done = _run("benchmarks.sweep", "--protocol", "wide", "--data", str(SAMPLE_DATA), "--size", "448x128",
                "--frame-steps", "3", "--max-frames", "19", "--direction", "forwards", "--synthetic", "",
                "--seeds", "2", "--set", "exact.reselect_rounds=1", "--json", str(out))
    assert done.returncode == 0, done.stderr[-2000:]
    assert "2 conditions x 2 RANSAC seed(s)" in done.stdout and "by more than twice its standard error" in done.stdout
    assert "the defaults, RANSAC seed 1 against seed 0:" in done.stdout
    report = json.loads(out.read_text())
    assert report["seeds"] == [0, 1] and [s["setting"] for s in report["settings"]] == [
        "defaults", "exact.reselect_rounds=1"]
    for setting in report["settings"]:
        assert sorted(setting["t_rel_percent"]) == ["448x128 06 k3", "448x128 06 k3 mirrored"]
        assert all(len(values) == 2 for values in setting["t_rel_percent"].values())
    clash = _run("benchmarks.sweep", "--protocol", "wide", "--data", str(SAMPLE_DATA), "--seeds", "2",
                 "--set", "ransac.seed=1,2")
    assert clash.returncode == 2 and "leave ransac.seed out of --set" in clash.stderr


def test_an_orbslam3_crash_on_a_condition_is_counted_not_fatal(tmp_path):
    # ORB-SLAM3 never initialises on a tiny render (too few stereo ORB matches) and crashes saving its trajectory
    from benchmarks.odometry import run_orbslam3
    from egomotion.baselines.orbslam3 import OrbSlamError, available

    if not available():
        pytest.skip("the baselines extra (pyorbslam3) is not installed")
    clip = synthetic_clip("turn", (96, 32), frames=4, cache=tmp_path)
    row = run_orbslam3(clip, "native", None, runs=1, keep_going=True)
    assert row["failed_runs"] == 1 and row["t_rel_percent"] is None and row["odometry"] is None
    assert "ORB-SLAM3 on 00 at native" in row["failures"][0] and row["no_estimate_frames"] == 4
    with pytest.raises(OrbSlamError):
        run_orbslam3(clip, "native", None, runs=1)


def test_the_table_compares_the_methods_also_on_the_conditions_they_all_have(sample_root):
    from benchmarks.odometry import wide_tables

    gt = open_kitti_sequence(sample_root, "06").gt_poses
    drifting = gt.copy()
    drifting[:, 0, 3] += np.linspace(0, 1.0, len(gt))
    ours, theirs = evaluate_odometry(gt, drifting), evaluate_odometry(gt, gt)

    def row(condition, method, metrics):
        return {"size": "448x128", "condition": condition, "method": method, "odometry": metrics,
                "t_rel_percent": None if metrics is None else metrics.t_rel_percent}

    results = [row("a", "exact", ours), row("a", "orbslam3", theirs), row("b", "exact", theirs),
               row("b", "orbslam3", None)]  # ORB-SLAM3 crashed on b
    text, summary = wide_tables(results, ["exact", "orbslam3"])
    assert "pooled, the 1 conditions all have" in text
    mine, orb = summary["448x128"]["exact"], summary["448x128"]["orbslam3"]
    assert mine["conditions"] == 2 and orb["conditions"] == 1 and orb["without_figure"] == ["b"]
    assert mine["common_pooled_t_rel_percent"] == pytest.approx(ours.t_rel_percent)
    assert mine["pooled_t_rel_percent"] == pytest.approx(ours.t_rel_percent / 2)  # b's segments have no error
    assert mine["worst_condition"] == mine["common_worst_condition"] == "a"


def test_the_learned_method_runs_the_protocol_with_the_model_it_is_given(tmp_path):
    from egomotion.models import save_checkpoint
    from egomotion.models.checkpoint import model_id_of
    from egomotion.models.networks import NetworkConfig, Networks

    networks = Networks.build(NetworkConfig(image_channels=1, input_size=(224, 64), disparity_input="stereo"))
    checkpoint = tmp_path / "untrained.ckpt"
    save_checkpoint(checkpoint, networks)
    out = tmp_path / "wide.json"
    done = _run("benchmarks.odometry", "--protocol", "wide", "--data", str(SAMPLE_DATA), "--sizes", "448x128",
                "--methods", "exact,learned", "--checkpoint", str(checkpoint), "--frame-steps", "2",
                "--mirror", "plain", "--direction", "forwards", "--max-frames", "11", "--synthetic", "",
                "--processes", "1", "--json", str(out))
    assert done.returncode == 0, done.stderr[-2000:]
    results = {r["method"]: r for r in json.loads(out.read_text())["results"]}
    assert results["learned"]["model_id"] == model_id_of(networks)  # the model named, not the shipped one
    assert results["exact"]["model_id"] != results["learned"]["model_id"]
    assert "learned t_rel %" in done.stdout
