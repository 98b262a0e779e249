"""The learned model in the batch service: an adaptation job writes a checkpoint into the models folder that a
later job names; an adapt-estimate job adapts the model and estimates with it in one job, its checkpoint among its
own results; a learned job without a checkpoint uses the model shipped in the package."""
from __future__ import annotations

import os
import shutil

import httpx
import pytest
import torch

from clients.http import EgomotionClient
from egomotion.models import NetworkConfig, Networks, load_checkpoint, save_checkpoint
from egomotion.models.default_model import DEFAULT_MODEL_PATH
from service_harness import FAST, SAMPLE_DATA_ROOT, USER_KEY, ServiceProcess, wait_for, wait_job

TINY_MODEL = "tiny.ckpt"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    models = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    save_checkpoint(models / TINY_MODEL, Networks.build(NetworkConfig(image_channels=1, input_size=(112, 32),
                                                                      disparity_input="stereo")))
    with ServiceProcess(tmp_path_factory.mktemp("service"), env={"EGOMOTION_MODELS_DIR": str(models)}) as service:
        service.models = models
        yield service


def _submit(client, options: dict):
    return client.post("/v1/jobs", json={"path": "kitti", "sequence": "06", "options": options})


def test_adaptation_job_writes_a_model_that_later_jobs_use(server) -> None:
    with server.client() as client:
        response = _submit(client, {"task": "adapt", "frontend": "learned", "checkpoint": TINY_MODEL,
                                    "adapt_minutes": 0.1, "model_name": "ours-06.ckpt"})
        assert response.status_code == 202, response.text
        job = wait_job(client, response.json()["id"], timeout=300)
        assert job["state"] == "succeeded", job.get("error")
        results = job["results"]
        assert results["model"] == "ours-06.ckpt" and "model.ckpt" in results["files"]
        adaptation = results["adaptation"]
        assert adaptation["steps"] >= 1 and adaptation["photometric_before"] > 0
        adapted = load_checkpoint(server.models / "ours-06.ckpt")
        assert adapted.model_id == adaptation["model_id"] != load_checkpoint(server.models / TINY_MODEL).model_id
        # the same name twice is refused before anything runs
        again = _submit(client, {"task": "adapt", "checkpoint": TINY_MODEL, "model_name": "ours-06.ckpt"})
        assert again.status_code == 422 and "exists already" in again.text
        # a later job names the adapted model
        response = _submit(client, {"frontend": "learned", "checkpoint": "ours-06.ckpt", "size": "224x64",
                                    "max_frames": 4})
        job = wait_job(client, response.json()["id"], timeout=120)
        assert job["state"] == "succeeded", job.get("error")
        motion = client.get(f"/v1/jobs/{job['id']}/motion").json()
        assert len(motion) == 3


ADAPT_ESTIMATE = {"task": "adapt-estimate", "frontend": "learned", "checkpoint": TINY_MODEL, "adapt_minutes": 0.05,
                  "max_frames": 5, **FAST}


def test_an_adapt_estimate_job_estimates_with_the_model_it_adapted(server, tmp_path) -> None:
    models_before = sorted(p.name for p in server.models.iterdir())
    initial = load_checkpoint(server.models / TINY_MODEL).model_id
    with server.client() as client:
        response = _submit(client, ADAPT_ESTIMATE)
        assert response.status_code == 202, response.text
        job = wait_job(client, response.json()["id"], timeout=300)
        assert job["state"] == "succeeded", job.get("error")
        assert job["frames_done"] == job["frames_total"] == 4  # the frame pairs counted last, not the seconds
        results = job["results"]
        assert {"poses.txt", "motion.csv", "metrics.json", "run.mcap", "adapt/model.ckpt",
                "adapt/adapt.json"} <= set(results["files"])
        assert results["frames"] and results["model"] is None  # nothing named in the models folder
        adaptation = results["adaptation"]
        assert adaptation["steps"] >= 1 and adaptation["photometric_before"] > 0 and adaptation["photometric_after"] > 0
        assert adaptation["initial_model_id"] == initial != adaptation["model_id"]
        assert adaptation["checkpoint"] == "adapt/model.ckpt"
        # the run used the adapted model
        metrics = client.get(f"/v1/jobs/{job['id']}/metrics").json()
        assert metrics["model_id"] == adaptation["model_id"], metrics
        assert len(client.get(f"/v1/jobs/{job['id']}/motion").json()) == 4
        # the adapted checkpoint is the job's own download
        ckpt = client.get(f"/v1/jobs/{job['id']}/adapt/model.ckpt")
        assert ckpt.status_code == 200, ckpt.text
        (tmp_path / "model.ckpt").write_bytes(ckpt.content)
        assert load_checkpoint(tmp_path / "model.ckpt").model_id == adaptation["model_id"]
        assert client.get(f"/v1/jobs/{job['id']}/adapt/adapt.json").json()["model_id"] == adaptation["model_id"]
    # the SDK writes it where egomotion run --adapt-minutes does: OUT/adapt/
    with EgomotionClient(server.url, api_key=USER_KEY) as sdk:
        written = sdk.download_results(job["id"], tmp_path / "out")
    assert written["adapt/model.ckpt"] == tmp_path / "out" / "adapt" / "model.ckpt"
    assert load_checkpoint(written["adapt/model.ckpt"]).model_id == adaptation["model_id"]
    assert (tmp_path / "out" / "poses.txt").is_file()
    assert sorted(p.name for p in server.models.iterdir()) == models_before


def test_an_adapt_estimate_job_needs_the_learned_front_end(server) -> None:
    with server.client() as client:
        response = _submit(client, {**ADAPT_ESTIMATE, "frontend": "classical"})
        assert response.status_code == 422, response.text
        assert response.headers["content-type"].startswith("application/problem+json")
        assert response.json()["field"] == "options.frontend" and "learned" in response.json()["detail"]
        named = _submit(client, {**ADAPT_ESTIMATE, "model_name": "kept.ckpt"})
        assert named.status_code == 422 and named.json()["field"] == "options.model_name", named.text


def test_an_adapt_estimate_job_is_cancelled_while_it_adapts(server) -> None:
    with server.client() as client:
        response = _submit(client, {**ADAPT_ESTIMATE, "adapt_minutes": 5})
        assert response.status_code == 202, response.text
        job_id = response.json()["id"]

        def training() -> bool:  # counting seconds of training (300), past the first
            job = client.get(f"/v1/jobs/{job_id}").json()
            return job["frames_total"] == 300 and job["frames_done"] >= 1

        wait_for(training, 180, interval=0.1, what="the adaptation to train")
        assert client.delete(f"/v1/jobs/{job_id}").status_code == 202
        job = wait_job(client, job_id, timeout=120)
        assert job["state"] == "cancelled", job
        assert job["results"] is None


def test_an_adaptation_job_is_cancelled_while_its_pseudo_labels_are_made(server) -> None:
    with server.client() as client:
        response = _submit(client, {"task": "adapt", "frontend": "learned", "checkpoint": TINY_MODEL,
                                    "adapt_minutes": 5, "model_name": "cancelled-early.ckpt"})
        assert response.status_code == 202, response.text
        job_id = response.json()["id"]

        def started() -> bool:  # counting seconds of training (300), none yet: the pseudo-labels come first
            job = client.get(f"/v1/jobs/{job_id}").json()
            return job["state"] == "running" and job["frames_total"] == 300

        wait_for(started, 120, interval=0.05, what="the adaptation to start")
        assert client.delete(f"/v1/jobs/{job_id}").status_code == 202
        job = wait_job(client, job_id, timeout=120)
        # cancelled, not failed: the labelling's own cancel reached the job as a cancel
        assert job["state"] == "cancelled", job
        assert job["frames_done"] == 0 and job["results"] is None
        assert not (server.models / "cancelled-early.ckpt").exists()


def test_an_adaptation_refuses_a_frame_linked_out_of_the_root_after_it_started(server, tmp_path) -> None:
    """Item 8 for adaptation jobs: the trainer's own reads are confined, at the moment each file is opened."""
    data = tmp_path / "data"
    shutil.copytree(SAMPLE_DATA_ROOT / "kitti", data / "kitti")
    outside = tmp_path / "outside.png"
    frame = data / "kitti" / "sequences" / "06" / "image_1" / "000050.png"  # read last: the pairs run in order
    shutil.copyfile(frame, outside)  # a valid image: only the confinement can refuse it
    env = {"EGOMOTION_MODELS_DIR": str(server.models), "EGOMOTION_DATA_ROOT": str(data)}
    with ServiceProcess(tmp_path / "service", env=env) as service, service.client() as client:
        response = _submit(client, {"task": "adapt", "checkpoint": TINY_MODEL, "adapt_minutes": 0.1,
                                    "model_name": "never-written.ckpt"})
        assert response.status_code == 202, response.text
        job_id = response.json()["id"]
        # counting seconds of training (6), not frames (50): the job's own open of the sequence is done, and
        # the trainer's reads are still to come
        wait_for(lambda: client.get(f"/v1/jobs/{job_id}").json()["frames_total"] == 6, 120, interval=0.05,
                 what="the adaptation to start training")
        # swapped in at once (a link renamed over the file): the job never sees the frame missing, only linked out
        link = frame.parent.parent / "000050-link.png"
        link.symlink_to(outside)
        os.replace(link, frame)
        job = wait_job(client, job_id, timeout=300)
        assert job["state"] == "failed", job
        assert "links outside the data root" in job["error"], job["error"]
        assert "<data root>/kitti/sequences/06/image_1/000050.png" in job["error"] and str(tmp_path) not in job["error"]
        assert not (server.models / "never-written.ckpt").exists()
        assert httpx.get(f"{service.url}/readyz").status_code == 200  # the service carries on


def test_adaptation_needs_a_models_folder(tmp_path) -> None:
    """An adapt job writes into the models folder; an adapt-estimate job from the shipped model needs none."""
    with ServiceProcess(tmp_path / "bare") as service, service.client() as client:
        response = _submit(client, {"task": "adapt"})
        assert response.status_code == 422 and "models folder" in response.text
        accepted = _submit(client, {"task": "adapt-estimate", "frontend": "learned"})
        assert accepted.status_code == 202, accepted.text
        assert client.delete(f"/v1/jobs/{accepted.json()['id']}").status_code in (200, 202)
        # the cancel takes effect at the first training step, after the pseudo-labels: a minute on a loaded machine
        assert wait_job(client, accepted.json()["id"], timeout=300)["state"] == "cancelled"
        named = _submit(client, {"task": "adapt-estimate", "frontend": "learned", "checkpoint": TINY_MODEL})
        assert named.status_code == 422 and named.json()["field"] == "options.checkpoint"


@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="this checkout has no shipped model file")
def test_learned_job_without_a_checkpoint_uses_the_shipped_model(server) -> None:
    shipped = load_checkpoint(DEFAULT_MODEL_PATH, with_optimizer=False).model_id
    with server.client() as client:
        response = _submit(client, {"frontend": "learned", "max_frames": 4})
        assert response.status_code == 202, response.text
        job = wait_job(client, response.json()["id"], timeout=120)
        assert job["state"] == "succeeded", job.get("error")
        metrics = client.get(f"/v1/jobs/{job['id']}/metrics")
        assert metrics.status_code == 200
        assert shipped in metrics.text  # the model id is reported with the results, as for a named checkpoint
