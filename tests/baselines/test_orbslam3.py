"""The ORB-SLAM3 stereo peer: our DBoW2 vocabulary, its settings and trajectory files, and short real runs.

The vocabulary and file-format tests need no extra; the runs skip with the reason where ``pyorbslam3`` (the
``baselines`` extra) is not installed. The first run on a machine trains the vocabulary into the user cache
(about a minute on 2 cores); later runs reuse it.
"""
from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from egomotion.baselines import orb_vocabulary as voc
from egomotion.baselines.orbslam3 import (EXTRA_HINT, OrbSlamError, available, read_tum_trajectory,
                                          run_isolated, settings_yaml)
from egomotion.data.kitti import open_kitti_sequence
from egomotion.evaluation.odometry import evaluate_odometry
from egomotion.poses import read_kitti_poses

needs_orbslam3 = pytest.mark.skipif(not available(), reason=f"pyorbslam3 is not installed ({EXTRA_HINT})")
CLIP_06 = "kitti_odom_06_stereo_f000-050"
CLIP_00 = "kitti_odom_00_stereo_f000-099"
ORB_SLAM2_00 = "kitti_odom_metric_reference/evo_test_data/KITTI_00_ORB.txt"


def test_vocabulary_round_trips_through_dbow2_text(tmp_path, shared_data):
    config = voc.VocabularyConfig(features=500)
    frames = voc.training_frames(shared_data)[:3]
    descriptors, image_ids = voc.orb_descriptors(frames, config)
    tree = voc.build_tree(descriptors, image_ids, config)
    path = tmp_path / "voc.txt"
    voc.write_text(tree, path)
    text = path.read_text()
    assert text.splitlines()[0] == "10 6 0 0"  # k, L, L1 scoring, TF-IDF weighting
    assert not text.endswith("\n")  # DBoW2's eof loop would read a trailing empty line as one more node
    back = voc.read_text(path)
    np.testing.assert_array_equal(back.parents, tree.parents)
    np.testing.assert_array_equal(back.descriptors[1:], tree.descriptors[1:])
    np.testing.assert_array_equal(back.is_leaf, tree.is_leaf)
    np.testing.assert_allclose(back.weights, tree.weights, rtol=1e-5)
    # every descriptor lands in exactly one word; words weigh log(3 / images seen in), inner nodes 0
    assert tree.words <= len(descriptors) and np.all(back.parents[1:] < np.arange(1, len(back.parents)))
    assert np.all(back.weights[~back.is_leaf] == 0)
    assert set(np.round(back.weights[back.is_leaf], 4)) <= {round(np.log(3 / n), 4) for n in (1, 2, 3)}
    # DBoW2 looks a descriptor up by descending to the nearest child at each level: a training descriptor must
    # reach a word at distance 0 (itself, or an identical one)
    children: dict[int, list[int]] = {}
    for node, parent in enumerate(back.parents[1:], start=1):
        children.setdefault(int(parent), []).append(node)
    reached = []
    for d in descriptors[::25]:
        node = 0
        while node in children:
            kids = children[node]
            node = kids[int(voc.hamming(d[None], back.descriptors[kids]).argmin())]
        reached.append(voc.hamming(d[None], back.descriptors[node][None])[0, 0])
    assert np.mean(np.array(reached) == 0) > 0.95, np.mean(reached)


def test_k_majority_separates_binary_clusters():
    rng = np.random.default_rng(1)
    prototypes = rng.integers(0, 256, size=(3, 32), dtype=np.uint8)
    bits = np.unpackbits(prototypes, axis=1)
    members = np.repeat(bits, 40, axis=0)
    flips = rng.random(members.shape) < 0.05  # 5 % of the 256 bits flipped: ~13 bits from the prototype
    noisy = np.packbits(members ^ flips, axis=1)
    centers, labels = voc.k_majority(noisy, 3, np.random.default_rng(0))
    assert len(centers) == 3
    assert all(len(set(labels[g * 40:(g + 1) * 40])) == 1 for g in range(3))  # each group in one cluster
    # the bitwise majority of 40 noisy copies is the prototype itself
    assert voc.hamming(centers, prototypes).min(axis=1).max() == 0


def test_vocabulary_parser_names_what_is_wrong(tmp_path):
    node = " ".join(["0", "1"] + ["7"] * 32 + ["0.5"])
    cases = {"10 6 0\n" + node: ":1: header", "10 6 0 0\n" + node + " 9": ":2: expected 35 fields",
             "10 6 0 0\n" + node.replace("0 1", "3 1", 1): "parent 3", "10 6 0 0\n" + node.replace("7", "300", 1): "bytes 0-255",
             "25 6 0 0\n" + node: "out of range", "10 6 0 0": "no nodes"}
    for text, message in cases.items():
        path = tmp_path / "bad.txt"
        path.write_text(text)
        with pytest.raises(voc.VocabularyError, match=message):
            voc.read_text(path)
    with pytest.raises(voc.VocabularyError, match="not found"):
        voc.read_text(tmp_path / "missing.txt")
    with pytest.raises(voc.VocabularyError, match="no training frames"):
        voc.training_frames(tmp_path)


def test_settings_file_is_two_pinhole_cameras_at_the_processing_size(sample_root):
    camera = open_kitti_sequence(sample_root, "06").camera.scaled(448, 128)
    fs = cv2.FileStorage(settings_yaml(camera), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    assert fs.getNode("Camera.type").string() == "PinHole"
    assert fs.getNode("Camera.width").real() == 448 and fs.getNode("Camera.height").real() == 128
    for cam in ("Camera1", "Camera2"):
        assert fs.getNode(f"{cam}.fx").real() == pytest.approx(camera.fx, abs=1e-5)
        assert fs.getNode(f"{cam}.cy").real() == pytest.approx(camera.cy, abs=1e-5)
    extrinsics = fs.getNode("Stereo.T_c1_c2").mat()
    np.testing.assert_allclose(extrinsics[:3, 3], [camera.baseline, 0, 0], atol=1e-6)
    np.testing.assert_allclose(extrinsics[:3, :3], np.eye(3))


def test_tum_trajectory_is_matched_by_time_held_and_rebased(tmp_path):
    times = np.array([0.0, 0.1037, 0.2079, 0.3118])
    start = np.eye(4)
    start[:3, 3] = (5.0, 0.0, 1.0)
    # frame 1 untracked; frame 2 turned 90 deg about y (qy = sin 45 deg) and 2 m ahead of the start
    rows = ["0.000000 5 0 1 0 0 0 1", "0.207900 5 0 3 0 0.7071068 0 0.7071068", "0.311800 5 0 4 0 0 0 1",
            "7.000000 0 0 0 0 0 0 1"]  # a stamp of no frame is ignored
    path = tmp_path / "tum.txt"
    path.write_text("\n".join(rows) + "\n")
    poses, tracked = read_tum_trajectory(path, times)
    assert tracked.tolist() == [True, False, True, True]
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(poses[1], poses[0])  # held
    np.testing.assert_allclose(poses[2][:3, 3], [0, 0, 2], atol=1e-6)
    np.testing.assert_allclose(poses[2][:3, :3], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-6)
    path.write_text("9.0 0 0 0 0 0 0 1\n")
    with pytest.raises(OrbSlamError, match="tracked none of the 4 frames"):
        read_tum_trajectory(path, times)


def test_module_imports_without_the_extra_and_says_how_to_install_it(tmp_path, sample_root):
    code = ("import sys; sys.modules['pyorbslam3'] = None\n"  # what an environment without the wheel sees
            "from egomotion.baselines import orbslam3\n"
            "assert not orbslam3.available()\n"
            "sys.exit(orbslam3.main(['--sequence', '06', '--out', sys.argv[1], '--data', sys.argv[2]]))")
    result = subprocess.run([sys.executable, "-c", code, str(tmp_path), str(sample_root)], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "pip install -e .[baselines]" in result.stderr and "pyorbslam3" in result.stderr


@pytest.fixture(scope="module")
def vocabulary(shared_data):
    return voc.vocabulary_path(shared_data)


@needs_orbslam3
def test_cached_vocabulary_is_a_full_k10_l6_tree(vocabulary):
    with open(vocabulary) as file:
        header, first = file.readline().split(), file.readline().split()
    assert header == ["10", "6", "0", "0"] and len(first) == 35 and first[0] == "0"


@needs_orbslam3
def test_short_stereo_run_gives_a_sane_trajectory(tmp_path, shared_data, vocabulary):
    run = run_isolated(shared_data / CLIP_06, "06", "448x128", tmp_path / "run", max_frames=20)
    assert run.poses.shape == (20, 4, 4) and run.summary["untracked_frames"] == 0
    np.testing.assert_allclose(run.poses[0], np.eye(4), atol=1e-6)
    sequence = open_kitti_sequence(shared_data / CLIP_06, "06").truncated(20)
    gt = np.linalg.inv(sequence.gt_poses[0]) @ sequence.gt_poses
    metrics = evaluate_odometry(gt, run.poses, lengths=(10, 20)).to_dict()
    assert 0.95 < metrics["path_length_ratio"] < 1.05  # metric scale from the stereo baseline
    assert metrics["t_rel_percent"] < 4.0  # measured 1.3 % over these 22 m
    assert run.poses[-1][2, 3] > 20  # forward, +z (KITTI camera axes)
    assert (tmp_path / "run" / "poses.txt").is_file() and run.summary["size"] == "448x128"


@needs_orbslam3
def test_bad_input_is_named(tmp_path, shared_data, vocabulary):
    with pytest.raises(OrbSlamError, match="sequence '99' not found"):
        run_isolated(shared_data / CLIP_06, "99", "448x128", tmp_path / "missing")
    with pytest.raises(ValueError, match="size must be WIDTHxHEIGHT"):
        run_isolated(shared_data / CLIP_06, "06", "wide", tmp_path / "size")


@needs_orbslam3
@pytest.mark.slow
def test_matches_the_published_orb_slam2_trajectory_of_00(tmp_path, shared_data, vocabulary):
    """One native run on KITTI 00 frames 0-99 against evo's ORB-SLAM2 stereo trajectory of the same frames
    (rebased to its first pose), on the benchmark's metric. Measured 2.74-2.85 % over six runs against 2.92 %
    (docs/benchmarks.md); a single run of a nondeterministic system on a loaded machine gets 25 % either way."""
    sequence = open_kitti_sequence(shared_data / CLIP_00, "00")
    gt = np.linalg.inv(sequence.gt_poses[0]) @ sequence.gt_poses
    reference = read_kitti_poses(shared_data / ORB_SLAM2_00)[: len(sequence)]
    reference = np.linalg.inv(reference[0]) @ reference
    published = evaluate_odometry(gt, reference).t_rel_percent
    assert published == pytest.approx(2.92, abs=0.01)
    run = run_isolated(shared_data / CLIP_00, "00", "native", tmp_path / "run")
    ours = evaluate_odometry(gt, run.poses).t_rel_percent
    assert 0.75 * published < ours < 1.25 * published, (ours, published)
