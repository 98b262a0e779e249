"""The pairs a model trains on beyond a clip's consecutive frames: frame gaps, mirrored sequences (cameras swapped,
images flipped) and synthetic streets labelled with their exact flow and disparity."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.cli import build_parser
from egomotion.cli.train import config_from_args
from egomotion.data.synthetic import make_scene, render_sequence
from egomotion.train.dataset import build_pairs
from egomotion.train.sources import find_sources, mirrored_source
from egomotion.train.synthetic_sources import SPEEDS, street_scene, synthetic_sources
from egomotion.train.trainer import Trainer
from test_train import few_frames_root, tiny_config

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_a_mirrored_source_reads_the_other_camera_flipped_with_its_principal_point_mirrored(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(10, 13))
    (source,) = find_sources([root])
    mirrored = mirrored_source(source)
    left, right = source.read(source.left[0]), source.read(source.right[0])
    np.testing.assert_array_equal(mirrored.read(mirrored.left[0]), right[:, ::-1])
    np.testing.assert_array_equal(mirrored.read(mirrored.right[0]), left[:, ::-1])
    assert mirrored.camera.cx == pytest.approx(source.camera.width - 1 - source.camera.cx)
    assert (mirrored.camera.fx, mirrored.camera.baseline) == (source.camera.fx, source.camera.baseline)
    # the same file, mirrored, is another image: the caches must not hand one out for the other
    assert mirrored.key(mirrored.left[0]) != source.key(source.right[0])
    with pytest.raises(ValueError, match="only an unmirrored"):
        mirrored_source(mirrored)


def test_mirrored_pairs_train_on_the_mirrored_images_with_labels_of_the_mirrored_world(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(10, 13))
    trainer = Trainer(tiny_config(root, tmp_path / "out", size=(224, 64), teacher=True, photometric_from_step=4,
                                  mirrored=True))
    names = [s.name for s in trainer.sources]
    assert names == ["06", "06 mirrored"]
    assert len(trainer.pairs) == 8  # 2 consecutive pairs, both time orders, each clip
    plain = next(k for k, p in enumerate(trainer.pairs) if p.source == 0 and p.i1 > p.i0)
    mirrored = next(k for k, p in enumerate(trainer.pairs) if p.source == 1 and p.i0 == trainer.pairs[plain].i0
                    and p.i1 == trainer.pairs[plain].i1)
    a, b = trainer.dataset[plain], trainer.dataset[mirrored]
    np.testing.assert_allclose(b["left0"].numpy(), a["right0"].numpy()[:, :, ::-1], atol=1e-6)
    labels = trainer.dataset.teacher
    for k in (plain, mirrored):  # a forward drive either way: left of the focus of expansion the flow points left
        flow, valid = labels.flow[k].astype(np.float32), labels.flow_valid[k]
        assert float(flow[:, :80, 0][valid[:, :80]].mean()) < 0
    # the mirrored world has the same depths: the disparity labels agree in distribution
    medians = [float(np.median(labels.disparity[k].astype(np.float32)[labels.disparity_valid[k]]))
               for k in (plain, mirrored)]
    assert medians[1] == pytest.approx(medians[0], rel=0.15)


def test_frame_gaps_respect_each_sources_own_bound_and_direction(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(10, 15))
    (source,) = find_sources([root])
    assert len(build_pairs([source], max_gap=3)) == 2 * (4 + 3 + 2)
    (street,) = synthetic_sources(1, (64, 32), frames=5)
    pairs = build_pairs([source, street], max_gap=3)
    street_pairs = [(p.i0, p.i1) for p in pairs if p.source == 1]
    assert street_pairs == [(0, 1), (1, 2), (2, 3), (3, 4)]  # forwards, one frame apart: where labels exist


def test_synthetic_streets_are_labelled_with_their_exact_flow_and_disparity(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(10, 12))
    trainer = Trainer(tiny_config(root, tmp_path / "out", size=(64, 32), teacher=True, photometric_from_step=4,
                                  synthetic=2))
    street = trainer.sources[1]
    assert street.layout == "synthetic" and street.name == "synthetic-0"
    k = next(k for k, p in enumerate(trainer.pairs) if p.source == 1 and p.i0 == 2)
    flow, flow_valid, disparity, disparity_valid = street.exact_labels.labels(2, 3)
    labels = trainer.dataset.teacher
    np.testing.assert_array_equal(labels.flow_valid[k], flow_valid)
    np.testing.assert_allclose(labels.flow[k].astype(np.float32)[flow_valid], flow[flow_valid], atol=0.02)
    np.testing.assert_allclose(labels.disparity[k].astype(np.float32)[disparity_valid], disparity[disparity_valid],
                               atol=0.02)
    item = trainer.dataset[k]
    np.testing.assert_allclose(item["left0"].numpy()[0] * 255, street.frames_from.image(2, False), atol=0.5)
    with pytest.raises(ValueError, match="forward pairs one frame apart"):
        street.exact_labels.labels(3, 2)


def test_faster_streets_move_further_a_frame():
    slow, fast = street_scene(0), street_scene(2 * 3)  # the same kind, speed factors 1 and 3
    assert slow.speed == make_scene(1000).speed and fast.speed == pytest.approx(SPEEDS[2] * make_scene(1006).speed)
    flows = [render_sequence(2, 64, 32, seed=1000 + n, scene=street_scene(n))[0] for n in (0, 6)]
    magnitude = [float(np.linalg.norm(f.flow, axis=2)[f.flow_valid].mean()) for f in flows]
    assert magnitude[1] > 1.3 * magnitude[0]  # translation-driven flow grows with speed (the sway does not)


def test_synthetic_streets_need_the_teacher_and_the_flags_reach_the_config(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(10, 12))
    with pytest.raises(ValueError, match="need the teacher"):
        Trainer(tiny_config(root, tmp_path / "out", synthetic=1))
    args = build_parser().parse_args(["train", "--data", str(root), "--steps", "1", "--out", str(tmp_path / "o"),
                                      "--max-gap", "3", "--mirrored", "--synthetic", "4"])
    config = config_from_args(args)
    assert (config.max_gap, config.mirrored, config.synthetic) == (3, True, 4)
    recipe = build_parser().parse_args(["train-recipe", "--data", str(root), "--out", str(tmp_path / "r")])
    assert (recipe.max_gap, recipe.mirrored, recipe.synthetic) == (3, True, 9)  # what made the shipped model
