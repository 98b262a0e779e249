"""The batch service's ``device`` setting: the worker's name, default and check; it reaches every job's Estimator."""
from __future__ import annotations

import pytest
import torch

from egomotion.estimator_options import EstimatorOptionsError
from egomotion.settings import SettingsError, load_settings
from egomotion.settings.service import ServiceSettings
from egomotion.settings.streaming import WorkerSettings
from service.__main__ import main as service_main
from egomotion.protocol.jobs import JobOptions
from service.runner import run_job

MISSING_GPU = "cuda:7"  # a device index no test machine here has
needs_missing_gpu = pytest.mark.skipif(torch.cuda.device_count() > 7, reason="this machine has a cuda:7")


@pytest.fixture
def no_env(monkeypatch):
    monkeypatch.delenv("EGOMOTION_CONFIG_FILE", raising=False)
    monkeypatch.delenv("EGOMOTION_DEVICE", raising=False)
    return monkeypatch


def test_same_name_default_and_check_as_the_worker(no_env):
    assert ServiceSettings().device == WorkerSettings().device == "cpu"
    for good in ("cpu", "auto", "cuda", "cuda:1"):
        assert load_settings(ServiceSettings, device=good).device == load_settings(WorkerSettings, device=good).device
    for bad in ("gpu", "cuda:x", "CPU"):
        for cls in (ServiceSettings, WorkerSettings):
            with pytest.raises(SettingsError, match="device.*cuda:N"):
                load_settings(cls, device=bad)
    no_env.setenv("EGOMOTION_DEVICE", "gpu")
    with pytest.raises(SettingsError, match="EGOMOTION_DEVICE"):
        load_settings(ServiceSettings)


def _run_sample_job(settings: ServiceSettings, sample_root, job_id: str) -> dict:
    return run_job(job_id, str(sample_root), "06", JobOptions(max_frames=3, hypotheses=30, linear_only=True),
                   settings, progress=lambda *a: None, should_cancel=lambda: False)


@needs_missing_gpu
def test_the_setting_reaches_the_jobs_estimator(sample_root, tmp_path):
    done = _run_sample_job(ServiceSettings(state_dir=tmp_path, device="auto", data_root=sample_root), sample_root,
                           "job-auto")
    assert "poses.txt" in done["files"]
    with pytest.raises(EstimatorOptionsError, match=f"EGOMOTION_DEVICE.*'{MISSING_GPU}'"):
        _run_sample_job(ServiceSettings(state_dir=tmp_path, device=MISSING_GPU, data_root=sample_root), sample_root,
                        "job-gpu")


@needs_missing_gpu
def test_a_missing_cuda_device_stops_the_service_at_start(no_env, tmp_path, capsys):
    code = service_main(["--device", MISSING_GPU, "--state-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2
    assert f"device (--device, EGOMOTION_DEVICE) is '{MISSING_GPU}'" in err
    assert not (tmp_path / "jobs.sqlite3").exists()  # nothing was started
