"""The model shipped in the package: it loads, its model_id is the model card's, ``--frontend learned`` without a
checkpoint uses it (CLI, estimator options, worker settings), and ``egomotion adapt`` fine-tunes it into a
checkpoint that a run accepts."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from egomotion.cli import main
from egomotion.estimator_options import EstimatorOptions
from egomotion.models import load_checkpoint, read_header
from egomotion.models.default_model import DEFAULT_MODEL_PATH, default_checkpoint

REPO = Path(__file__).resolve().parents[2]
MODEL_CARD = REPO / "docs" / "model-card.md"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def card_model_id() -> str:
    """The ``model_id`` the model card states (its "model_id: `...`" line)."""
    match = re.search(r"model_id[^`\n]*`([0-9a-f]{12})`", MODEL_CARD.read_text())
    assert match, "docs/model-card.md states no model_id"
    return match.group(1)


def test_shipped_model_loads_and_matches_its_card():
    path = default_checkpoint()
    assert path == DEFAULT_MODEL_PATH and path.stat().st_size < 15 * 1024 * 1024
    ckpt = load_checkpoint(path)
    assert ckpt.model_id == read_header(path)["model_id"] == card_model_id()
    assert ckpt.optimizer_state is None  # weights only
    config = ckpt.networks.config
    assert config.input_size == (448, 128) and config.image_channels == 1 and config.disparity_input == "stereo"
    assert all(p.dtype == torch.float32 for p in ckpt.networks.flow.parameters())  # float16 on disk, float32 here


def test_learned_without_a_checkpoint_uses_the_shipped_model(sample_root, tmp_path, capsys):
    shipped = load_checkpoint(default_checkpoint(), with_optimizer=False).model_id
    estimator = EstimatorOptions(frontend="learned").build()
    assert estimator.frontend.model_id == shipped
    out = tmp_path / "run"
    assert main(["run", "--data", str(sample_root), "--sequence", "06", "--frontend", "learned", "--max-frames", "12",
                 "--quiet", "--out", str(out)]) == 0
    assert f"model_id {shipped}" in capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["model_id"] == shipped and metrics["frontend"] == "learned"
    assert metrics["no_estimate_frames"] == 0
    # a trained model moves: the estimate's path is within a factor of two of the ground truth's (an untrained
    # one reports almost no motion, a ratio near 0)
    assert 0.5 < metrics["path_length_ratio"] < 2.0

    from egomotion.settings.streaming import WorkerSettings

    worker = EstimatorOptions.from_fields(WorkerSettings(frontend="learned"))
    assert worker.checkpoint is None and worker.build().frontend.model_id == shipped


def test_adapt_on_the_sample_writes_a_checkpoint_a_run_accepts(sample_root, tmp_path, capsys):
    out = tmp_path / "adapt"
    assert main(["adapt", "--data", str(sample_root), "--sequence", "06", "--minutes", "0.15", "--threads", "1",
                 "--quiet", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out.strip().splitlines()[-1])
    assert "photometric loss" in captured.err and result["steps"] >= 1
    assert result["initial_model_id"] == load_checkpoint(default_checkpoint(), with_optimizer=False).model_id
    assert result["model_id"] != result["initial_model_id"]
    assert json.loads((out / "adapt.json").read_text())["model_id"] == result["model_id"]
    assert result["photometric_before"] > 0 and result["photometric_after"] > 0
    run = tmp_path / "run"
    assert main(["run", "--data", str(sample_root), "--sequence", "06", "--frontend", "learned", "--checkpoint",
                 str(out / "model.ckpt"), "--max-frames", "4", "--quiet", "--out", str(run)]) == 0
    assert json.loads((run / "metrics.json").read_text())["model_id"] == result["model_id"]
    # bad input: one line naming the problem
    assert main(["adapt", "--data", str(sample_root), "--sequence", "99", "--minutes", "1", "--out",
                 str(tmp_path / "x")]) == 2
    assert "99" in capsys.readouterr().err
    assert main(["adapt", "--data", str(sample_root), "--sequence", "06", "--minutes", "0", "--out",
                 str(tmp_path / "y")]) == 2
    assert "--minutes must be positive" in capsys.readouterr().err
