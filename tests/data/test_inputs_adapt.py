"""Training reads any input: a bag's frames are a training source (rectified as read), and ``egomotion adapt``
fine-tunes on a bag with nothing but ``--data``."""
from __future__ import annotations

import json

import numpy as np
import pytest

from egomotion.cli import main
from egomotion.train.sources import find_sources
from inputs_support import make_clip, raw_models, write_bag


def test_a_raw_bag_is_a_training_source_of_rectified_frames(sample_root, tmp_path):
    clip = make_clip(sample_root, tmp_path / "kitti", 4)
    bag = write_bag(clip, tmp_path / "raw", "mcap", raw=raw_models(clip))
    (source,) = find_sources([bag])
    assert source.name == "raw" and source.layout == "ros2" and len(source) == 4
    assert source.camera == clip.camera
    left = source.read(source.left[2]).astype(float)
    assert np.abs(left - clip.lefts[2])[8:-8, 8:-8].mean() < 6  # rectified, not the raw image
    assert str(source.left[2]) != str(source.right[2])  # the dataset's cache keys
    assert find_sources([bag], ["raw"])[0].frames == [0, 1, 2, 3]


@pytest.mark.slow  # the teacher labels, two photometric evaluations and the training: about a minute shared
def test_adapt_on_a_bag_writes_a_checkpoint(sample_root, tmp_path, capsys):
    clip = make_clip(sample_root, tmp_path / "kitti", 6)
    bag = write_bag(clip, tmp_path / "bag", "sqlite3")
    out = tmp_path / "adapt"
    assert main(["adapt", "--data", str(bag), "--minutes", "0.02", "--threads", "1", "--quiet",
                 "--out", str(out)]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["steps"] >= 1 and (out / "model.ckpt").is_file()
