"""The batch service records each job as run.mcap: ``GET /v1/jobs/{id}/run.mcap`` serves it under the same rules
as the other results (owner and admins only, 409 before success), and the job page links it; ``egomotion serve
--foxglove`` gives its stream worker the live Foxglove server."""
from __future__ import annotations

import asyncio
import io
from collections import Counter

import httpx
from mcap.reader import make_reader

from foxglove_support import server_info
from service_harness import ADMIN_KEY, FAST, OTHER_KEY, USER_KEY, ServiceProcess, auth, free_port, sign_in, wait_job

FRAMES = 4


def test_a_job_s_run_mcap_is_served_to_its_owner_and_linked_from_its_page(tmp_path):
    with ServiceProcess(tmp_path / "service") as server, server.client(USER_KEY) as client:
        created = client.post("/v1/jobs", json={"path": "kitti", "sequence": "06",
                                                "options": {**FAST, "max_frames": FRAMES}})
        assert created.status_code == 202, created.text
        job_id = created.json()["id"]
        early = client.get(f"/v1/jobs/{job_id}/run.mcap")
        assert early.status_code in (200, 409)  # 409 results-not-ready unless the short job already finished
        if early.status_code == 409:
            assert early.json()["type"] == "urn:egomotion:problem:results-not-ready"
        job = wait_job(client, job_id)
        assert job["state"] == "succeeded", job
        assert "run.mcap" in job["results"]["files"]

        answer = client.get(f"/v1/jobs/{job_id}/run.mcap")
        assert answer.status_code == 200 and answer.headers["content-type"] == "application/octet-stream"
        assert 'filename="run.mcap"' in answer.headers["content-disposition"]
        reader = make_reader(io.BytesIO(answer.content))
        counts = Counter(channel.topic for _, channel, _ in reader.iter_messages())
        assert counts == {topic: FRAMES - 1 for topic in (
            "/camera/left", "/egomotion/inliers", "/egomotion/depth", "/egomotion/pose", "/egomotion/path",
            "/egomotion/ground_truth", "/tf")}
        assert {m.name: m.metadata["job_id"] for m in reader.iter_metadata()} == {"egomotion": job_id}

        # the ownership rules of every result route: another key does not see the job, an admin does
        assert httpx.get(f"{server.url}/v1/jobs/{job_id}/run.mcap", headers=auth(OTHER_KEY)).status_code == 404
        assert httpx.get(f"{server.url}/v1/jobs/{job_id}/run.mcap", headers=auth(ADMIN_KEY)).content == answer.content
        assert httpx.get(f"{server.url}/v1/jobs/{job_id}/run.mcap").status_code == 401

        with sign_in(server.url, USER_KEY) as browser:
            page = browser.get(f"/ui/jobs/{job_id}").text
        assert f'href="/v1/jobs/{job_id}/run.mcap"' in page


def test_serve_foxglove_gives_its_stream_worker_the_live_server(tmp_path):
    zenoh_port, foxglove_port = free_port(), free_port()
    command = ["-m", "egomotion", "serve", "--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}",
               "--foxglove", f"127.0.0.1:{foxglove_port}"]
    with ServiceProcess(tmp_path / "serve", command=command):  # ready: its stream worker serves
        info = asyncio.run(server_info(f"ws://127.0.0.1:{foxglove_port}", timeout=30))
    assert info["name"].startswith("egomotion worker ")
