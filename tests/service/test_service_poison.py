"""Poison jobs against a real ``python -m service``: oversized frames refused, a job whose process
is killed retried up to ``max_attempts`` and then failed with the reason while the API carries on, a job past
``job_timeout_s`` stopped, and a job that keeps taking the whole server down not queued again forever."""
from __future__ import annotations

import io
import json
import os
import re
import signal

import cv2
import httpx
import numpy as np
import pytest

from service_harness import FAST, USER_KEY, ServiceProcess, sample_entries, wait_for, wait_job, zip_bytes

MAX_PIXELS = 500_000  # the sample's 1226x370 (453,620 pixels) passes
# the whole sample at full size with 50x the hypotheses: well past 4 s even on a fast machine (a native frame with the
# default 100 takes ~0.1 s of CPU now, so 300 no longer made the job long)
LONG = {"size": "native", "hypotheses": 5000}


def _png(width: int, height: int) -> bytes:
    ok, data = cv2.imencode(".png", np.zeros((height, width), np.uint8))
    assert ok
    return data.tobytes()


def _upload(client, entries: dict[str, bytes], options: dict | None = None):
    files = {"archive": ("seq.zip", io.BytesIO(zip_bytes(entries)), "application/zip")}
    return client.post("/v1/jobs", files=files, data={"options": json.dumps(options or FAST)})


def _job_pid(server: ServiceProcess, job_id: str, attempt: int) -> int:
    """The process running ``attempt`` of the job, as the service logs it."""
    pattern = re.compile(rf"job {job_id} attempt {attempt} runs in process (\d+)")
    try:
        return int(wait_for(lambda: (m := pattern.search(server.log_tail(10**7))) and m.group(1), 120,
                            what=f"attempt {attempt} of job {job_id} to start").strip())
    except AssertionError as exc:  # say what the service did instead
        raise AssertionError(f"{exc}; the service's log ends:\n{server.log_tail(3000)}") from None


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    # No job time limit here: a kill test that reached its job late (a loaded machine) must not find it timed out.
    with ServiceProcess(tmp_path_factory.mktemp("service"),
                        env={"EGOMOTION_MAX_FRAME_PIXELS": str(MAX_PIXELS), "EGOMOTION_MAX_ATTEMPTS": "2"}) as service:
        yield service


@pytest.fixture()
def client(server):
    with server.client(USER_KEY) as c:
        yield c


def test_oversized_frames_are_refused_before_decoding(client) -> None:
    entries = sample_entries(3)
    big = {**entries, "sequences/06/image_0/000000.png": _png(1000, 1000),
           "sequences/06/image_1/000000.png": _png(1000, 1000)}
    answer = _upload(client, big)
    assert answer.status_code == 422, answer.text
    problem = answer.json()
    assert problem["type"].endswith("frame-too-large") and problem["field"] == "archive"
    assert "1000x1000" in problem["detail"] and "max_frame_pixels" in problem["detail"]
    assert "/jobs/" not in problem["detail"]  # no server path

    late = {**entries, "sequences/06/image_0/000002.png": _png(1000, 1000)}  # met only when the job reads it
    job = wait_job(client, _upload(client, late).json()["id"])
    assert job["state"] == "failed" and "max_frame_pixels" in job["error"] and "/jobs/" not in job["error"], job


def test_a_killed_job_process_is_retried_then_failed_and_the_api_carries_on(server, client) -> None:
    job_id = client.post("/v1/jobs", json={"path": "kitti", "sequence": "06", "options": LONG}).json()["id"]
    for attempt in (1, 2):
        pid = _job_pid(server, job_id, attempt)
        assert pid != server.proc.pid
        os.kill(pid, signal.SIGKILL)
    job = wait_job(client, job_id)
    assert job["state"] == "failed" and job["attempts"] == 2, job
    assert "killed by signal 9" in job["error"] and "max_attempts 2" in job["error"], job
    assert server.proc.poll() is None and httpx.get(f"{server.url}/readyz").status_code == 200
    short = client.post("/v1/jobs", json={"path": "kitti", "sequence": "06", "options": {**FAST, "max_frames": 3}})
    assert wait_job(client, short.json()["id"])["state"] == "succeeded"


def test_a_job_past_its_time_limit_is_stopped(tmp_path) -> None:
    with ServiceProcess(tmp_path / "state", env={"EGOMOTION_JOB_TIMEOUT_S": "4"}) as service:
        with service.client(USER_KEY) as client:
            job_id = client.post("/v1/jobs", json={"path": "kitti", "sequence": "06", "options": LONG}).json()["id"]
            job = wait_job(client, job_id)
            assert job["state"] == "failed" and "job_timeout_s 4 s" in job["error"], job
            assert 0 < job["frames_done"] < job["frames_total"]
            assert service.proc.poll() is None and httpx.get(f"{service.url}/readyz").status_code == 200


def test_a_job_that_keeps_killing_the_server_is_not_queued_forever(tmp_path) -> None:
    service = ServiceProcess(tmp_path / "state", env={"EGOMOTION_MAX_ATTEMPTS": "2"})
    try:
        service.start()
        with service.client() as client:
            job_id = client.post("/v1/jobs", json={"path": "kitti", "sequence": "06", "options": LONG}).json()["id"]
        for attempt in (1, 2):
            pid = _job_pid(service, job_id, attempt)
            service.kill()  # the whole server, as a job that exhausts the machine's memory would
            try:
                os.kill(pid, signal.SIGKILL)  # and its orphaned job process
            except ProcessLookupError:
                pass
            service.start()
        with service.client() as client:
            job = client.get(f"/v1/jobs/{job_id}").json()
        assert job["state"] == "failed" and job["attempts"] == 2 and "max_attempts 2" in job["error"], job
    finally:
        service.stop()
