"""``egomotion model-info``: the model that ships by default, a named checkpoint, or an untrained architecture."""
from __future__ import annotations

import json

from egomotion.cli import main
from egomotion.models import PAPER_PARAMS, load_checkpoint, read_header
from egomotion.models.default_model import DEFAULT_MODEL_PATH
from egomotion.models.networks import count_parameters


def _info(capsys, *argv: str) -> dict:
    assert main(["model-info", *argv]) == 0
    return json.loads(capsys.readouterr().out)


def test_without_a_checkpoint_it_describes_the_model_that_ships(capsys):
    info = _info(capsys)
    shipped = load_checkpoint(DEFAULT_MODEL_PATH, with_optimizer=False)
    assert info["shipped"] is True and info["checkpoint"] == str(DEFAULT_MODEL_PATH)
    assert info["model_id"] == shipped.model_id == read_header(DEFAULT_MODEL_PATH)["model_id"]
    assert info["image_channels"] == shipped.networks.config.image_channels == 1  # grey, not an RGB default
    assert info["config"]["disparity_input"] == "stereo"
    assert info["flow_params"] == count_parameters(shipped.networks.flow)
    assert info["disparity_params"] == count_parameters(shipped.networks.disparity)
    assert info["total_params"] == info["flow_params"] + info["disparity_params"]


def test_a_named_checkpoint_is_described_as_such(capsys):
    info = _info(capsys, "--checkpoint", str(DEFAULT_MODEL_PATH))
    assert info["shipped"] is False and info["model_id"] == read_header(DEFAULT_MODEL_PATH)["model_id"]


def test_channels_describe_an_untrained_network_against_the_paper(capsys):
    rgb = _info(capsys, "--channels", "3")
    assert rgb["model_id"] is None and rgb["checkpoint"] is None and rgb["config"]["image_channels"] == 3
    assert rgb["difference_from_paper"] == rgb["total_params"] - PAPER_PARAMS
    assert main(["model-info", "--channels", "3", "--checkpoint", str(DEFAULT_MODEL_PATH)]) == 2
    assert "not both" in capsys.readouterr().err
