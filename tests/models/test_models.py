"""Networks (architecture, output ranges), model-info, checkpoints (round trip, ids, bad files)."""
from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from egomotion.cli import main
from egomotion.models import (PAPER_PARAMS, CheckpointError, NetworkConfig, Networks, check_size, load_checkpoint,
                              model_id_of, read_header, save_checkpoint)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_model_info_json(capsys):
    assert main(["model-info", "--channels", "3"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["bottleneck"] == [256, 8, 28]
    assert info["total_params"] == info["flow_params"] + info["disparity_params"]
    assert info["difference_from_paper"] == info["total_params"] - PAPER_PARAMS
    # The paper's mini networks: 2,943,496 parameters for both; ours are within 5 %.
    assert abs(info["total_params"] - PAPER_PARAMS) / PAPER_PARAMS < 0.05
    assert main(["model-info", "--channels", "1"]) == 0
    grey = json.loads(capsys.readouterr().out)
    assert grey["flow_params"] < info["flow_params"]  # conv1 sees 2 instead of 6 channels


def test_outputs_multiscale_positive_disparity():
    nets = Networks.build(NetworkConfig(image_channels=3))
    x = torch.rand(2, 3, 128, 448)
    with torch.no_grad():
        flows = nets.flow(torch.cat((x, x.flip(0)), dim=1))
        disps = nets.disparity(x)
    assert [tuple(f.shape) for f in flows] == [(2, 2, 128, 448), (2, 2, 16, 56), (2, 2, 8, 28)]
    assert [tuple(d.shape) for d in disps] == [(2, 2, 128, 448), (2, 2, 16, 56), (2, 2, 8, 28)]
    limit = nets.config.max_disparity * 448
    for d in disps:
        assert float(d.min()) > 0 and float(d.max()) < limit
    # Initial disparity is near the configured start (a fraction of the width), flow near zero.
    assert abs(float(disps[0].mean()) - nets.config.disparity_init * 448) < 1.0
    assert float(flows[0].abs().max()) < 2.0


def test_size_and_config_validation():
    check_size(448, 128)
    with pytest.raises(ValueError, match="multiples of 16"):
        check_size(450, 128)
    with pytest.raises(ValueError):
        NetworkConfig(image_channels=2)
    with pytest.raises(ValueError):
        NetworkConfig(disparity_init=0.5, max_disparity=0.2)
    config = NetworkConfig(image_channels=1, input_size=(224, 64))
    assert NetworkConfig.from_dict(config.to_dict()) == config


def test_checkpoint_round_trip_identical_outputs(tmp_path):
    torch.manual_seed(1)
    nets = Networks.build(NetworkConfig(image_channels=1, input_size=(224, 64)))
    for p in nets.flow.net.predict2.parameters():
        torch.nn.init.normal_(p, std=0.05)  # make the outputs depend visibly on the weights
    path = tmp_path / "a.ckpt"
    model_id = save_checkpoint(path, nets, step=7, epoch=1, train={"note": "test"})
    loaded = load_checkpoint(path)
    assert loaded.model_id == model_id == model_id_of(nets) == read_header(path)["model_id"]
    assert (loaded.step, loaded.epoch, loaded.train["note"], loaded.optimizer_state) == (7, 1, "test", None)
    assert loaded.networks.config == nets.config
    x = torch.rand(1, 1, 64, 224)
    pair = torch.cat((x, x.roll(3, dims=-1)), dim=1)
    nets.eval(), loaded.networks.eval()
    with torch.no_grad():
        for a, b in zip(nets.flow(pair) + nets.disparity(x), loaded.networks.flow(pair) + loaded.networks.disparity(x)):
            assert torch.equal(a, b)
    # Different weights, different id.
    with torch.no_grad():
        next(nets.flow.parameters()).add_(1e-3)
    assert model_id_of(nets) != model_id


def test_bad_checkpoints_give_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.ckpt")
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="not a safetensors"):
        load_checkpoint(junk)
    other = tmp_path / "other.safetensors"
    save_file({"x": torch.zeros(2)}, str(other))
    with pytest.raises(CheckpointError, match="not an egomotion checkpoint"):
        load_checkpoint(other)
    assert main(["model-info", "--checkpoint", str(junk)]) == 2


def test_upconv_at_low_resolution_equals_upsample_then_convolve():
    """_Upconv's phase-decomposed computation against its definition, values and gradients (float64)."""
    from egomotion.models.networks import _Upconv

    torch.manual_seed(5)
    layer = _Upconv(6, 5, 0.1).double()
    x = torch.rand(2, 6, 7, 9, dtype=torch.float64, requires_grad=True)
    ours, reference = layer(x), layer.reference(x)
    assert ours.shape == reference.shape == (2, 5, 14, 18)
    torch.testing.assert_close(ours, reference, rtol=1e-12, atol=1e-12)
    weights = torch.rand_like(ours)
    grads = torch.autograd.grad((ours * weights).sum(), (x, layer.conv[0].weight, layer.conv[0].bias))
    reference_grads = torch.autograd.grad((reference * weights).sum(), (x, layer.conv[0].weight, layer.conv[0].bias))
    for a, b in zip(grads, reference_grads):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
