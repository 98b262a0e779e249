"""Job retention (``job_retention_s``): finished jobs past it lose their record and their files; nothing else does."""
from __future__ import annotations

import uuid
from datetime import timedelta
from pathlib import Path

from sqlalchemy import update

from service.store import JobRecord, JobStore, utcnow
from service_harness import FAST, ServiceProcess, wait_for, wait_job


def _job() -> JobRecord:
    return JobRecord(id=uuid.uuid4().hex, owner="owner-a", state="queued", source="path", sequence="06",
                     data_path="/data/kitti", options={}, frames_total=10, frames_done=0, attempts=0,
                     restarted=False, cancel_requested=False, idempotency_key=None, request_hash="h")


def check_delete_expired(store: JobStore) -> None:
    """Shared by the SQLite test here and the PostgreSQL one (tests/service/test_service_postgres.py)."""
    def finished(state: str, ago_s: float) -> str:
        job = store.create(_job())[0]
        claimed = store.claim_next("runner-1")
        assert claimed is not None and claimed.id == job.id
        assert store.finish(job.id, "runner-1", state)
        with store.engine.begin() as conn:
            conn.execute(update(JobRecord).where(JobRecord.id == job.id)
                         .values(finished_at=utcnow() - timedelta(seconds=ago_s)))
        return job.id

    old = {finished("succeeded", 120), finished("failed", 90), finished("cancelled", 61)}
    recent = finished("succeeded", 5)
    running = store.create(_job())[0].id
    assert store.claim_next("runner-1").id == running
    with store.engine.begin() as conn:  # a job running for long is not expired, whatever its age
        conn.execute(update(JobRecord).where(JobRecord.id == running)
                     .values(created_at=utcnow() - timedelta(hours=1), started_at=utcnow() - timedelta(hours=1)))
    queued = store.create(_job())[0].id

    assert set(store.delete_expired(60)) == old
    assert all(store.get(job_id) is None for job_id in old)
    assert {j.id for j in store.list(None, None, 100, 0)[0]} == {recent, running, queued}
    assert store.delete_expired(60) == []  # nothing left to delete: idempotent across replicas


def test_delete_expired_takes_only_finished_jobs_past_the_retention(tmp_path: Path) -> None:
    store = JobStore(f"sqlite:///{tmp_path / 'jobs.sqlite3'}")
    try:
        check_delete_expired(store)
    finally:
        store.close()


def test_a_finished_job_disappears_after_the_retention_with_its_files(tmp_path: Path) -> None:
    service = ServiceProcess(tmp_path / "state", env={"EGOMOTION_JOB_RETENTION_S": "3"})
    service.start()
    try:
        with service.client() as client:
            job_id = client.post("/v1/jobs", json={"path": "kitti", "sequence": "06",
                                                   "options": {**FAST, "max_frames": 3}}).json()["id"]
            assert wait_job(client, job_id)["state"] == "succeeded"
            folder = service.state_dir / "jobs" / job_id
            assert (folder / "output" / "poses.txt").is_file()  # served until the retention has passed
            assert client.get(f"/v1/jobs/{job_id}/poses").status_code == 200
            wait_for(lambda: client.get(f"/v1/jobs/{job_id}").status_code == 404, 30, what="the job to expire")
            assert not folder.exists()
            assert client.get(f"/v1/jobs/{job_id}/poses").status_code == 404
        assert f"job {job_id} deleted" in service.log_tail(20000)
    finally:
        service.stop()
