"""EstimatorOptions: validation naming the option, the one build recipe, devices, JSON round trip, and the
faces that convert to it (CLI flags, worker settings, service job options)."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from egomotion.estimator_options import EstimatorOptions, EstimatorOptionsError

pytestmark = pytest.mark.usefixtures("one_torch_thread")

NO_CUDA = not torch.cuda.is_available()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from egomotion.models import NetworkConfig, Networks, save_checkpoint

    torch.manual_seed(3)
    path = tmp_path_factory.mktemp("ckpt") / "small.ckpt"
    model_id = save_checkpoint(path, Networks.build(NetworkConfig(image_channels=3, input_size=(224, 64))))
    return path, model_id


@pytest.mark.parametrize("field, value, words", [
    ("size", "12x12", "too small"),
    ("size", "wide", "WIDTHxHEIGHT"),
    ("hypotheses", 0, "greater than or equal to 1"),
    ("hypotheses", 10**9, "less than or equal to 10000"),  # one batch of draws: a memory bomb, refused
    ("threshold", 0.0, "greater than 0"),
    ("device", "gpu", "cuda:N"),
    ("device", "cuda:x", "cuda:N"),
    ("frontend", "sift", "classical"),
    ("torch_threads", 0, "greater than or equal to 1"),
])
def test_validation_errors_name_the_field(field, value, words):
    with pytest.raises(ValidationError) as info:
        EstimatorOptions(**{field: value})
    (error,) = info.value.errors()
    assert error["loc"] == (field,) and words in error["msg"]
    # the same through the CLI flags and through plain fields, as one line naming the option
    with pytest.raises(EstimatorOptionsError, match=f"^--{field.replace('_', '-')}: .*{words}"):
        EstimatorOptions.from_args(argparse.Namespace(**{field: value}))
    with pytest.raises(EstimatorOptionsError, match=f"^{field}: .*{words}"):
        EstimatorOptions.from_fields({field: value})


def test_unknown_option_is_refused():
    with pytest.raises(ValidationError, match="sise"):
        EstimatorOptions(sise="448x128")


def test_build_gives_the_configured_classical_estimator():
    estimator = EstimatorOptions(size="224x64", hypotheses=30, threshold=2.5, seed=7, linear_only=True).build()
    assert estimator.frontend.name == "classical"
    config = estimator.config
    assert config.size == (224, 64) and config.linear_only
    assert (config.ransac.hypotheses, config.ransac.threshold_px, config.ransac.seed) == (30, 2.5, 7)
    default = EstimatorOptions().build().config
    assert default.size == (448, 128) and not default.linear_only
    assert (default.ransac.hypotheses, default.ransac.threshold_px, default.ransac.seed) == (100, 1.0, 0)
    assert EstimatorOptions(size="native", seed=None).build().config.size is None
    assert EstimatorOptions(seed=None).build().config.ransac.seed is None


def test_learned_on_the_cpu_runs_onnxruntime(checkpoint):
    path, model_id = checkpoint
    estimator = EstimatorOptions(frontend="learned", checkpoint=str(path), size="224x64").build()
    assert estimator.frontend.name == "learned" and estimator.frontend.model_id == model_id
    assert estimator.frontend.runtime == "onnx"
    if NO_CUDA:  # auto falls back to the CPU
        assert EstimatorOptions(device="auto").resolved_device() == "cpu"
        auto = EstimatorOptions(frontend="learned", checkpoint=str(path), device="auto").build()
        assert auto.frontend.runtime == "onnx"


def test_cuda_frontend_options_use_torch_on_that_device():
    options = EstimatorOptions(frontend="learned", checkpoint="model.ckpt", device="cuda:1")
    assert options.frontend_options("cuda:1") == {"runtime": "torch", "device": "cuda:1"}
    assert options.frontend_options("cpu") == {"runtime": "onnx"}
    assert EstimatorOptions(device="cuda").frontend_options("cuda") == {}  # classical: OpenCV whatever the device


@pytest.mark.skipif(not NO_CUDA, reason="needs a machine without CUDA")
@pytest.mark.parametrize("device", ["cuda", "cuda:0"])
def test_cuda_without_cuda_is_a_clear_error(device):
    with pytest.raises(EstimatorOptionsError, match=r"setting device \(--device, EGOMOTION_DEVICE\) is "
                                                   rf"'{device}', but CUDA is not available"):
        EstimatorOptions(device=device).build()


@pytest.mark.skipif(NO_CUDA, reason="needs CUDA")
def test_learned_on_cuda_runs_torch_there_and_matches_the_cpu(checkpoint, sample_root):
    from egomotion.data.kitti import open_kitti_sequence

    path, _ = checkpoint
    gpu = EstimatorOptions(frontend="learned", checkpoint=str(path), size="224x64", device="cuda").build()
    assert gpu.frontend.runtime == "torch" and gpu.frontend.device.type == "cuda"
    cpu = EstimatorOptions(frontend="learned", checkpoint=str(path), size="224x64").build()
    with pytest.raises(EstimatorOptionsError, match="CUDA device"):
        EstimatorOptions(device=f"cuda:{torch.cuda.device_count()}").build()
    seq = open_kitti_sequence(sample_root, "06")
    f0, f1 = seq.frame(0), seq.frame(1)
    on_gpu = gpu.step(f0.left, f0.right, f1.left, seq.camera)
    on_cpu = cpu.step(f0.left, f0.right, f1.left, seq.camera)
    # same networks; TF32 convolutions on the GPU differ from float32 onnxruntime by ~1e-3 relative
    np.testing.assert_allclose(on_gpu.depth, on_cpu.depth, rtol=1e-2, atol=1e-2)


def test_torch_threads_are_set_when_building():
    before = torch.get_num_threads()
    wanted = 2 if before == 1 else 1
    try:
        EstimatorOptions(torch_threads=wanted).build()
        assert torch.get_num_threads() == wanted
        torch.set_num_threads(before)
        EstimatorOptions(torch_threads=None).build()  # None leaves torch's setting alone
        assert torch.get_num_threads() == before
    finally:
        torch.set_num_threads(before)


def test_opencv_and_blas_threads_are_set_when_building():
    """One thread each by default (the overlapped sequence stages); None leaves the library's setting alone."""
    import cv2
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads() -> set[int]:
        return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}

    before_cv, saved_blas = cv2.getNumThreads(), threadpool_limits(limits=None)
    try:
        cv2.setNumThreads(2)
        threadpool_limits(limits=2, user_api="blas")
        EstimatorOptions(opencv_threads=None, blas_threads=None).build()
        assert cv2.getNumThreads() == 2 and blas_threads() == {2}
        EstimatorOptions().build()
        assert cv2.getNumThreads() == 1 and blas_threads() == {1}
    finally:
        cv2.setNumThreads(before_cv)
        saved_blas.restore_original_limits()


def test_model_dump_round_trips_through_json():
    options = EstimatorOptions(frontend="learned", checkpoint="/models/a.ckpt", size="native", linear_only=True,
                               hypotheses=7, threshold=0.5, seed=None, device="auto", torch_threads=3)
    text = json.dumps(options.model_dump())
    assert EstimatorOptions.model_validate(json.loads(text)) == options
    assert EstimatorOptions.from_fields(json.loads(text)) == options
    assert EstimatorOptions.model_validate(EstimatorOptions().model_dump()) == EstimatorOptions()


def test_cli_flags_give_the_options():
    from egomotion.cli.run import add_estimator_options

    parser = argparse.ArgumentParser()
    add_estimator_options(parser)
    assert EstimatorOptions.from_args(parser.parse_args([])) == EstimatorOptions()
    args = parser.parse_args(["--size", "224x64", "--device", "auto", "--torch-threads", "2", "--linear-only",
                              "--hypotheses", "9", "--threshold", "1.5", "--seed", "4"])
    assert EstimatorOptions.from_args(args) == EstimatorOptions(size="224x64", device="auto", torch_threads=2,
                                                                linear_only=True, hypotheses=9, threshold=1.5, seed=4)
    remote = argparse.ArgumentParser()  # submit: the server picks the device
    add_estimator_options(remote, local=False)
    with pytest.raises(SystemExit):
        remote.parse_args(["--device", "cuda"])
    assert EstimatorOptions.from_args(remote.parse_args(["--size", "224x64"])).device == "cpu"


def test_worker_settings_carry_device_and_threads(monkeypatch):
    from egomotion.settings import SettingsError, load_settings
    from egomotion.settings.streaming import WorkerSettings

    monkeypatch.delenv("EGOMOTION_CONFIG_FILE", raising=False)
    monkeypatch.setenv("EGOMOTION_DEVICE", "auto")
    monkeypatch.setenv("EGOMOTION_TORCH_THREADS", "2")
    settings = load_settings(WorkerSettings, size="224x64", hypotheses=12)
    assert EstimatorOptions.from_fields(settings) == EstimatorOptions(size="224x64", hypotheses=12, device="auto",
                                                                      torch_threads=2)
    monkeypatch.setenv("EGOMOTION_DEVICE", "gpu")
    with pytest.raises(SettingsError, match=r"device \(EGOMOTION_DEVICE\): device must be .*'gpu'"):
        load_settings(WorkerSettings)


def test_service_job_options_convert_through_estimator_options(tmp_path):
    from egomotion.settings.service import ServiceSettings
    from egomotion.protocol.jobs import JobOptions
    from service.runner import estimator_options

    models = tmp_path / "models"
    models.mkdir()
    (models / "m.ckpt").write_bytes(b"")
    settings = ServiceSettings(state_dir=tmp_path, models_dir=models)
    options = estimator_options(JobOptions(frontend="learned", checkpoint="m.ckpt", size="224x64", hypotheses=5,
                                           threshold=2.0, seed=3, linear_only=True, max_frames=4), settings)
    assert options == EstimatorOptions(frontend="learned", checkpoint=str((models / "m.ckpt").resolve()),
                                       size="224x64", hypotheses=5, threshold=2.0, seed=3, linear_only=True)
    # no checkpoint named: none passed on, so the estimator loads the model shipped in the package
    assert estimator_options(JobOptions(frontend="learned"), settings).checkpoint is None
    with pytest.raises(ValueError, match="size 10x10 is too small"):  # the job's model has the estimator's bounds
        JobOptions(size="10x10")
