"""The batch service over real HTTP: a ``python -m service`` process (uvicorn on loopback, SQLite file)."""
from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from clients.http import AsyncEgomotionClient, EgomotionClient
from egomotion.cli import main as egomotion_main
from service_harness import (ADMIN_KEY, FAST, OTHER_KEY, SAMPLE_DATA_ROOT, USER_KEY, ServiceProcess, auth,
                             sample_entries, tar_bytes, wait_for, wait_job, zip_bytes)

UPLOAD_LIMIT = 8 * 1024 * 1024


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with ServiceProcess(tmp_path_factory.mktemp("service"),
                        env={"EGOMOTION_CONCURRENCY": "2", "EGOMOTION_MAX_UPLOAD_BYTES": str(UPLOAD_LIMIT)}) as service:
        yield service


@pytest.fixture()
def client(server):
    with server.client(USER_KEY) as c:
        yield c


def _submit(client, options: dict, sequence: str = "06", path: str = "kitti", key: str | None = None):
    headers = {"Idempotency-Key": key} if key else {}
    return client.post("/v1/jobs", json={"path": path, "sequence": sequence, "options": options}, headers=headers)


def _cli_run(out: Path, options: dict) -> Path:
    """``egomotion run --mcap`` in this process with the same settings (a service job records its run.mcap too)."""
    argv = ["run", "--data", str(SAMPLE_DATA_ROOT / "kitti"), "--sequence", "06", "--out", str(out), "--quiet", "--mcap"]
    for name, value in options.items():
        argv += [f"--{name.replace('_', '-')}", str(value)]
    assert egomotion_main(argv) == 0
    return out


# ---- the main job ------------------------------------------------------------------------------------------
def test_sample_job_matches_egomotion_run(server, client, tmp_path: Path) -> None:
    options = {"max_frames": 5}  # the CLI's default estimator settings (448x128, 100 hypotheses)
    path_job = _submit(client, options)
    assert path_job.status_code == 202, path_job.text
    assert path_job.headers["location"] == f"/v1/jobs/{path_job.json()['id']}"
    with EgomotionClient(server.url, api_key=USER_KEY) as sdk:
        upload_job = sdk.submit_folder(SAMPLE_DATA_ROOT / "kitti", "06", options)
        assert upload_job.source == "upload" and upload_job.frames_total == 4
        cli = _cli_run(tmp_path / "cli", options)
        expected = (cli / "poses.txt").read_text()
        for job_id in (path_job.json()["id"], upload_job.id):
            job = sdk.wait(job_id, timeout=180)
            assert job.state == "succeeded" and job.frames_done == 4 and job.attempts == 1 and not job.restarted
            assert client.get(f"/v1/jobs/{job_id}/poses").text == expected  # identical, not just close
            np.testing.assert_array_equal(sdk.poses(job_id)[:, :3, :], np.loadtxt(cli / "poses.txt").reshape(-1, 3, 4))

        # the SDK writes the files `egomotion run` writes, with the same content where it is deterministic
        files = sdk.download_results(upload_job.id, tmp_path / "sdk")
        assert set(files) == {p.name for p in cli.iterdir()}
        assert (tmp_path / "sdk" / "poses.txt").read_text() == expected
        for name in [n for n in files if n.startswith("inliers_")]:
            assert (tmp_path / "sdk" / name).read_bytes() == (cli / name).read_bytes()
        rows = sdk.motion(upload_job.id)
        csv_rows = [line.split(",")[:10] for line in (cli / "motion.csv").read_text().splitlines()[1:]]
        assert [[str(r.frame), r.status] for r in rows] == [row[:2] for row in csv_rows]
        assert [round(r.tz, 6) for r in rows] == [float(row[5]) for row in csv_rows]
        metrics = sdk.metrics(upload_job.id)
        assert metrics.frames == 5 and metrics.ate_rmse_m == json.loads((cli / "metrics.json").read_text())["ate_rmse_m"]

        # every frame's mask and depth are kept: overlays for all frames, 16-bit depth in metres
        job = sdk.get_job(upload_job.id)
        assert job.results.frames == [0, 1, 2, 3]
        for frame in job.results.frames:
            png = cv2.imdecode(np.frombuffer(sdk.inliers_png(job.id, frame), np.uint8), cv2.IMREAD_COLOR)
            assert png is not None and png.shape[:2] == (370, 1226)
            # the border was never judged: untinted grey, in the run's overlays and the service's own alike
            corner = png[:20, :20].astype(int)
            assert (corner[..., 0] == corner[..., 1]).all() and (corner[..., 1] == corner[..., 2]).all()
            depth = sdk.depth(job.id, frame)
            assert depth.shape == (128, 448) and (depth > 0).mean() > 0.5 and np.median(depth[depth > 0]) < 100
        missing = client.get(f"/v1/jobs/{job.id}/depth/4.png")
        assert missing.status_code == 404 and missing.json()["field"] == "frame"
        assert client.get(f"/v1/jobs/{job.id}/motion", params={"format": "csv"}).text.startswith("frame,status")
        assert client.get(f"/v1/jobs/{job.id}/trajectory.png").content[:4] == b"\x89PNG"


def test_submit_command_writes_what_run_writes(server, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("EGOMOTION_API_KEY", USER_KEY)
    options = {**FAST, "max_frames": 4}
    argv = ["submit", "--server", server.url, "--data", str(SAMPLE_DATA_ROOT / "kitti"), "--sequence", "06",
            "--out", str(tmp_path / "submit"), "--quiet"]
    for name, value in options.items():
        argv += [f"--{name.replace('_', '-')}", str(value)]
    assert egomotion_main(argv) == 0
    cli = _cli_run(tmp_path / "cli", options)
    assert {p.name for p in (tmp_path / "submit").iterdir()} == {p.name for p in cli.iterdir()}
    assert (tmp_path / "submit" / "poses.txt").read_text() == (cli / "poses.txt").read_text()
    monkeypatch.setenv("EGOMOTION_API_KEY", "wrong")
    assert egomotion_main(argv) == 2  # a clear one-line error, exit code 2


# ---- security ---------------------------------------------------------------------------------------------
def test_keys_are_required_and_jobs_are_private(server, client) -> None:
    import httpx

    health = httpx.get(f"{server.url}/healthz")
    assert health.status_code == 200  # health needs no key
    for headers in ({}, auth("not-a-key"), {"Authorization": "Basic dXNlcjpwYXNz"}):
        r = httpx.get(f"{server.url}/v1/jobs", headers=headers)
        assert r.status_code == 401 and r.headers["content-type"].startswith("application/problem+json")
        assert r.json()["field"] == "Authorization" and "Bearer" in r.headers["www-authenticate"]
    assert httpx.get(f"{server.url}/metrics").status_code == 401

    job = _submit(client, {**FAST, "max_frames": 2}).json()
    with server.client(OTHER_KEY) as other:
        for method, path in [("GET", ""), ("GET", "/events"), ("GET", "/poses"), ("GET", "/inliers/0.png"),
                             ("DELETE", "")]:
            r = other.request(method, f"/v1/jobs/{job['id']}{path}")
            assert r.status_code == 404, (method, path, r.text)
            assert r.json()["title"] == "Not Found"
        assert job["id"] not in [j["id"] for j in other.get("/v1/jobs").json()["items"]]
    with server.client(ADMIN_KEY) as admin:
        assert admin.get(f"/v1/jobs/{job['id']}").status_code == 200
        assert job["id"] in [j["id"] for j in admin.get("/v1/jobs", params={"limit": 100}).json()["items"]]
    wait_job(client, job["id"])


def test_a_finished_job_is_purged_with_its_files_and_a_running_one_is_not(server, client) -> None:
    from clients.http import ApiError

    whole = _submit(client, FAST).json()  # all 51 frames: still queued or running when asked to purge
    refused = client.delete(f"/v1/jobs/{whole['id']}", params={"purge": "true"})
    assert refused.status_code == 409 and refused.json()["field"] == "job_id" and "cancel it first" in refused.text
    assert client.delete(f"/v1/jobs/{whole['id']}").status_code == 202  # cancel, then purge once stopped
    assert wait_job(client, whole["id"])["state"] == "cancelled"
    assert client.delete(f"/v1/jobs/{whole['id']}", params={"purge": "true"}).status_code == 204

    short = _submit(client, {**FAST, "max_frames": 3}).json()
    assert wait_job(client, short["id"])["state"] == "succeeded"
    folder = server.state_dir / "jobs" / short["id"]
    assert (folder / "output" / "poses.txt").is_file()
    with server.client(OTHER_KEY) as other:  # other users' jobs do not exist for them
        assert other.delete(f"/v1/jobs/{short['id']}", params={"purge": "true"}).status_code == 404
    with EgomotionClient(server.url, api_key=USER_KEY) as sdk:
        sdk.purge(short["id"])
        assert not folder.exists()
        for job_id in (short["id"], whole["id"]):
            assert client.get(f"/v1/jobs/{job_id}").status_code == 404
        with pytest.raises(ApiError) as gone:
            sdk.purge(short["id"])
        assert gone.value.status == 404
    assert f"job {short['id']} purged" in server.log_tail(200000)


def _upload(client, data: bytes, name: str = "seq.zip", **fields):
    return client.post("/v1/jobs", files={"archive": (name, data, "application/octet-stream")}, data=fields)


@pytest.mark.parametrize("archive, detail", [
    (zip_bytes({**sample_entries(2), "../../escape.txt": b"x"}), "'..'"),
    (zip_bytes(sample_entries(2), symlinks={"sequences/06/calib2.txt": "/etc/passwd"}), "link"),
    (tar_bytes(sample_entries(2), symlinks={"poses/06.txt": "../../../../etc/passwd"}), "link"),
], ids=["zip-dotdot", "zip-symlink", "tar-symlink"])
def test_unsafe_archives_are_rejected(server, client, archive: bytes, detail: str) -> None:
    before = len(list((server.state_dir / "jobs").iterdir()))
    r = _upload(client, archive)
    assert r.status_code == 422, r.text
    problem = r.json()
    assert problem["field"] == "archive" and detail in problem["detail"]
    assert problem["type"] == "urn:egomotion:problem:unsafe-archive"
    assert len(list((server.state_dir / "jobs").iterdir())) == before  # nothing left behind


def test_oversized_upload_and_bad_requests_name_the_field(server, client) -> None:
    big = _upload(client, os.urandom(UPLOAD_LIMIT + 1024))
    assert big.status_code == 413 and big.json()["field"] == "archive" and str(UPLOAD_LIMIT) in big.json()["detail"]

    for path in ("..", "../..", "/etc", "kitti/../.."):
        r = _submit(client, {}, path=path)
        assert r.status_code == 403 and r.json()["field"] == "path", (path, r.text)
        assert "outside the server's data root" in r.json()["detail"]
    cases = [
        (_submit(client, {}, path="nope"), 422, "path"),
        (_submit(client, {}, sequence="99"), 422, "sequence"),
        (_submit(client, {}, sequence="../06"), 422, "sequence"),
        (_submit(client, {"hypotheses": 0}), 422, "options.hypotheses"),
        (_submit(client, {"size": "10x10"}), 422, "options.size"),
        (_submit(client, {"frontend": "learned", "checkpoint": "missing.ckpt"}), 422, "options.checkpoint"),
        (_submit(client, {"bogus": 1}), 422, "options.bogus"),
        (client.post("/v1/jobs", content=b"{not json", headers={"content-type": "application/json"}), 400, "body"),
        (client.post("/v1/jobs", content=b"x", headers={"content-type": "text/plain"}), 415, "Content-Type"),
        (_upload(client, b"not an archive at all"), 415, "archive"),
        (_upload(client, zip_bytes(sample_entries(2)), sequence="07"), 422, "sequence"),
        (_upload(client, zip_bytes(sample_entries(2)), options="{"), 422, "options"),
        (_upload(client, zip_bytes(sample_entries(2)), options='{"threshold": -1}'), 422, "options.threshold"),
        (client.get("/v1/jobs", params={"limit": 0}), 422, "limit"),
        (client.get("/v1/jobs", params={"state": "exploded"}), 422, "state"),
    ]
    for response, status, field in cases:
        assert response.status_code == status, (field, response.text)
        body = response.json()
        assert response.headers["content-type"].startswith("application/problem+json")
        assert body["field"] == field and body["status"] == status and body["detail"], body


def _past_upper_bounds() -> list[tuple[str, float]]:
    """Every option of the Estimator with an upper bound, and a value just past it."""
    import annotated_types

    from egomotion.estimator_options import EstimationFields

    found = []
    for name, field in EstimationFields.model_fields.items():
        for bound in field.metadata:
            if isinstance(bound, annotated_types.Le):
                found.append((name, bound.le + 1))
    return found


def test_options_past_the_estimators_bounds_get_a_422_naming_the_field(client) -> None:
    """Before: the job model took up to 100,000 hypotheses where the Estimator takes 10,000, so a job asking 50,000
    was accepted (202) and failed in the runner. Now every bound is the Estimator's own, on both kinds of body."""
    past = _past_upper_bounds()
    assert {"hypotheses", "window", "threshold", "seed"} <= {name for name, _ in past}
    for name, value in [("hypotheses", 50_000), *past]:
        for response in (_submit(client, {name: value}),
                         _upload(client, zip_bytes(sample_entries(2)), options=json.dumps({name: value}))):
            assert response.status_code == 422, (name, value, response.text)
            assert response.json()["field"] == f"options.{name}", response.json()
    detail = _submit(client, {"hypotheses": 50_000}).json()["detail"]
    assert "options.hypotheses" in detail and "10000" in detail, detail


def test_idempotency_key_returns_the_same_job(client) -> None:
    first = _submit(client, {**FAST, "max_frames": 2}, key="retry-1")
    again = _submit(client, {**FAST, "max_frames": 2}, key="retry-1")
    assert first.status_code == again.status_code == 202
    assert first.json()["id"] == again.json()["id"] and again.headers["idempotent-replayed"] == "true"
    archive = zip_bytes(sample_entries(2))
    up1 = client.post("/v1/jobs", files={"archive": ("a.zip", archive)}, data={"options": json.dumps(FAST)},
                      headers={"Idempotency-Key": "upload-1"})
    up2 = client.post("/v1/jobs", files={"archive": ("a.zip", archive)}, data={"options": json.dumps(FAST)},
                      headers={"Idempotency-Key": "upload-1"})
    assert up1.status_code == 202 and up1.json()["id"] == up2.json()["id"]
    conflict = _submit(client, {**FAST, "max_frames": 3}, key="retry-1")
    assert conflict.status_code == 422 and conflict.json()["field"] == "Idempotency-Key"
    for job in (first.json(), up1.json()):
        assert wait_job(client, job["id"])["state"] == "succeeded"


# ---- executor -----------------------------------------------------------------------------------------------
def test_concurrent_jobs_all_finish_and_events_stream(server, client) -> None:
    async def submit_all():
        async with AsyncEgomotionClient(server.url, api_key=USER_KEY) as sdk:
            import asyncio

            jobs = await asyncio.gather(
                sdk.submit_folder(SAMPLE_DATA_ROOT / "kitti", "06", {**FAST, "max_frames": 3}),  # an upload
                *(sdk.submit_path("kitti", "06", {**FAST, "max_frames": 3 + i}) for i in range(1, 4)))
            assert [j.source for j in jobs] == ["upload", "path", "path", "path"]
            return await asyncio.gather(*(sdk.wait(j.id, timeout=180) for j in jobs))

    import asyncio

    done = asyncio.run(submit_all())
    assert [j.state for j in done] == ["succeeded"] * 4
    assert [j.frames_done for j in done] == [2, 3, 4, 5]
    with EgomotionClient(server.url, api_key=USER_KEY) as sdk:
        events = list(sdk.events(done[0].id))  # a finished job: one final event
        assert [e.state for e in events] == ["succeeded"]
        job = sdk.submit_path("kitti", "06", {**FAST, "max_frames": 6})
        seen = list(sdk.events(job.id))
        assert seen[-1].state == "succeeded" and seen[-1].frames_done == 5
        progress = [e.frames_done for e in seen]
        assert progress == sorted(progress) and len(set(progress)) >= 2
        page = sdk.list_jobs(state="succeeded", limit=2)
        assert len(page.items) == 2 and page.next_offset == 2 and page.total >= 5
        assert all(j.state == "succeeded" for j in page.items)
    metrics = client.get("/metrics").text
    assert 'egomotion_jobs{state="succeeded"}' in metrics and "egomotion_frame_latency_seconds_bucket" in metrics


def test_cancel_stops_a_running_job(server, client) -> None:
    job = _submit(client, {"max_frames": 51}).json()  # ~50 frames at 448x128: seconds per frame on 2 cores
    wait_for(lambda: client.get(f"/v1/jobs/{job['id']}").json()["frames_done"] >= 1, 120, what="first frame")
    r = client.delete(f"/v1/jobs/{job['id']}")
    assert r.status_code == 202 and r.json()["cancel_requested"]
    final = wait_job(client, job["id"], timeout=60)
    assert final["state"] == "cancelled" and final["frames_done"] < 50
    assert client.get(f"/v1/jobs/{job['id']}/poses").status_code == 409
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 200  # already cancelled
    queued = [_submit(client, {"max_frames": 51}).json() for _ in range(3)]  # two run, one waits
    cancelled = client.delete(f"/v1/jobs/{queued[2]['id']}").json()
    assert cancelled["state"] == "cancelled" and cancelled["attempts"] == 0  # never started
    for other in queued[:2]:
        client.delete(f"/v1/jobs/{other['id']}")
    assert all(wait_job(client, j["id"], timeout=60)["state"] == "cancelled" for j in queued)


def test_readiness_reports_each_check(server) -> None:
    import httpx

    ready = httpx.get(f"{server.url}/readyz").json()
    assert ready["ready"] and set(ready["checks"]) >= {"database", "executor", "model", "results_dir"}
    assert all(c["ok"] for c in ready["checks"].values())
    docs = httpx.get(f"{server.url}/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()
    schema = httpx.get(f"{server.url}/openapi.json").json()
    assert set(schema["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]) == {"application/json",
                                                                                  "multipart/form-data"}
