"""A service killed with SIGKILL mid-job loses nothing: on restart the interrupted job runs again (its record
says so) and the queued one runs; results equal an uninterrupted ``egomotion run``."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from clients.http import EgomotionClient

from egomotion.cli import main as egomotion_main
from service.store import JobStore
from service_harness import SAMPLE_DATA_ROOT, USER_KEY, ServiceProcess, sample_entries, wait_for, wait_job, zip_bytes


def _records(service: ServiceProcess):
    """The job rows as the killed process left them in its SQLite file."""
    store = JobStore(f"sqlite:///{service.state_dir / 'jobs.sqlite3'}")
    try:
        return store.list(None, None, 100, 0)[0]
    finally:
        store.close()


def test_sigkill_mid_job_then_restart_finishes_every_accepted_job(tmp_path: Path) -> None:
    service = ServiceProcess(tmp_path / "state", env={"EGOMOTION_CONCURRENCY": "1"})
    service.start()
    try:
        with service.client() as client:
            # the whole sample at 448x128 (~2 s of pairs; at 224x64 the job could finish before the kill landed)
            running = client.post("/v1/jobs", json={"path": "kitti", "sequence": "06", "options": {}})
            queued = client.post("/v1/jobs", files={"archive": ("s.zip", zip_bytes(sample_entries(3)))},
                                 data={"options": '{"size": "224x64", "hypotheses": 30}'})
            assert running.status_code == queued.status_code == 202
            running_id, queued_id = running.json()["id"], queued.json()["id"]
            wait_for(lambda: client.get(f"/v1/jobs/{running_id}").json()["frames_done"] >= 2, 120, interval=0.05,
                     what="the first job to be mid-run")
            waiter = ThreadPoolExecutor(1)  # an SDK client following the queued job across the crash
            followed = waiter.submit(EgomotionClient(service.url, api_key=USER_KEY).wait, queued_id, timeout=240)
            service.kill()  # SIGKILL: no shutdown handler, no commit of anything in flight
        jobs = {j.id: j for j in _records(service)}
        assert jobs[running_id].state == "running" and 2 <= jobs[running_id].frames_done < 50  # killed mid-job
        assert jobs[queued_id].state == "queued"
        orphan = service.state_dir / "jobs" / ("f" * 32) / "input"  # an upload killed before its commit
        orphan.mkdir(parents=True)

        service.start()
        assert not orphan.parent.exists()  # never accepted, so cleaned up
        with service.client() as client:
            first = wait_job(client, running_id, timeout=180)
            second = wait_job(client, queued_id, timeout=180)
            assert first["state"] == "succeeded" and first["attempts"] == 2 and first["restarted"] is True
            assert first["frames_done"] == first["frames_total"] == 50
            assert second["state"] == "succeeded" and second["attempts"] == 1 and second["restarted"] is False
            assert followed.result(timeout=60).state == "succeeded"  # the SDK's wait survived the restart
            waiter.shutdown()
            poses = client.get(f"/v1/jobs/{running_id}/poses").text
            listed = {j["id"] for j in client.get("/v1/jobs", params={"limit": 100}).json()["items"]}
            assert listed == {running_id, queued_id}
        assert "interrupted job(s) queued again" in service.log_tail(20000)
    finally:
        service.stop()

    out = tmp_path / "cli"
    assert egomotion_main(["run", "--data", str(SAMPLE_DATA_ROOT / "kitti"), "--sequence", "06",
                           "--out", str(out), "--quiet"]) == 0
    assert poses == (out / "poses.txt").read_text()  # the restarted run is the same run


def test_sigterm_gives_running_jobs_back_to_the_queue(tmp_path: Path) -> None:
    service = ServiceProcess(tmp_path / "state")
    service.start()
    try:
        with service.client() as client:
            # the whole sample at 448x128 (~2 s): long enough that the stop lands mid-job on an idle machine too
            job = client.post("/v1/jobs", json={"path": "kitti", "sequence": "06", "options": {}}).json()
            wait_for(lambda: client.get(f"/v1/jobs/{job['id']}").json()["frames_done"] >= 1, 120, what="a frame")
        service.stop()  # graceful: the job stops at its next frame and is queued again
        assert service.proc.returncode in (0, -15), service.log_tail()  # uvicorn re-raises SIGTERM after shutdown
        service.start()
        with service.client() as client:
            final = wait_job(client, job["id"], timeout=180)
        assert final["state"] == "succeeded" and final["restarted"] and final["attempts"] == 2
    finally:
        service.stop()
