"""The job store and the service on a real PostgreSQL server (loopback, started by the test): what several
replicas sharing one database rely on. Each replica claims atomically, never the same job twice; a replica
SIGKILLed mid-job loses nothing: another takes the job over once its lease expires and finishes it."""
from __future__ import annotations

import threading
import uuid
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import update

from egomotion.cli import main as egomotion_main
from postgres_harness import PostgresServer, server_binaries, unavailable_reason
from service.store import IdempotencyConflict, JobRecord, JobStore, utcnow
from service_harness import FAST, SAMPLE_DATA_ROOT, ServiceProcess, wait_for, wait_job
from test_service_retention import check_delete_expired

UNAVAILABLE = unavailable_reason()
pytestmark = pytest.mark.skipif(UNAVAILABLE is not None, reason=UNAVAILABLE or "")


@pytest.fixture(scope="module")
def database_url():
    with PostgresServer(server_binaries()) as url:
        yield url


@pytest.fixture
def store(database_url):
    store = JobStore(database_url)
    with store.engine.begin() as conn:  # every test starts from an empty queue
        conn.execute(JobRecord.__table__.delete())
    yield store
    store.close()


def _job(owner: str = "owner-a", key: str | None = None, request_hash: str = "h1") -> JobRecord:
    return JobRecord(id=uuid.uuid4().hex, owner=owner, state="queued", source="path", sequence="06",
                     data_path="/data/kitti", options={"size": "448x128", "nested": {"k": [1, 2]}},
                     frames_total=10, frames_done=0, attempts=0, restarted=False, cancel_requested=False,
                     idempotency_key=key, request_hash=request_hash)


def test_jobs_round_trip_with_json_options_aware_times_and_idempotency(store):
    job, created = store.create(_job(key="retry-1"))
    assert created
    read = store.get(job.id)
    assert read.options == {"size": "448x128", "nested": {"k": [1, 2]}}
    assert read.created_at.tzinfo is not None and abs(read.created_at - utcnow()) < timedelta(minutes=1)
    again, created = store.create(_job(key="retry-1"))  # the same request retried: the first job
    assert not created and again.id == job.id
    with pytest.raises(IdempotencyConflict):
        store.create(_job(key="retry-1", request_hash="h2"))  # the key reused for another request
    other, created = store.create(_job(owner="owner-b", key="retry-1"))  # keys are per owner
    assert created and other.id != job.id
    jobs, total = store.list("owner-a", None, 10, 0)
    assert total == 1 and [j.id for j in jobs] == [job.id]
    assert store.count_by_state() == {"queued": 2}


def test_two_replicas_never_claim_the_same_job(store, database_url):
    ids = {store.create(_job())[0].id for _ in range(40)}
    replicas = [store, JobStore(database_url)]
    claimed: list[tuple[str, str]] = []
    lock = threading.Lock()

    def drain(replica: JobStore, runner: str) -> None:
        while (job := replica.claim_next(runner)) is not None:
            with lock:
                claimed.append((job.id, runner))

    threads = [threading.Thread(target=drain, args=(replicas[i % 2], f"runner-{i}")) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    replicas[1].close()
    assert sorted(job_id for job_id, _ in claimed) == sorted(ids)  # each job once, none left queued
    rows = {j.id: j for j in store.list(None, None, 100, 0)[0]}
    assert all(rows[job_id].state == "running" and rows[job_id].runner_id == runner and rows[job_id].attempts == 1
               for job_id, runner in claimed)


def test_a_replica_takes_over_only_jobs_whose_lease_expired(store, database_url):
    stale, fresh = store.create(_job())[0], store.create(_job())[0]
    assert store.claim_next("dead-replica").id == stale.id and store.claim_next("live-replica").id == fresh.id
    with store.engine.begin() as conn:  # the dead replica's last heartbeat: two minutes ago
        conn.execute(update(JobRecord).where(JobRecord.id == stale.id)
                     .values(heartbeat_at=utcnow() - timedelta(minutes=2)))
    other = JobStore(database_url)
    try:
        assert other.recover(all_running=False, lease_s=60.0) == [stale.id]
        taken = other.claim_next("other-replica")
        assert taken.id == stale.id and taken.attempts == 2 and taken.restarted
        # the dead replica, were it only slow, can no longer report progress on or finish the job it lost
        assert store.progress(stale.id, "dead-replica", 3, 10) is None
        assert not store.finish(stale.id, "dead-replica", "succeeded")
        assert store.get(fresh.id).state == "running" and store.get(fresh.id).runner_id == "live-replica"
    finally:
        other.close()


# The paper's size, not the tests' usual 224x64: the 50 pairs must still be running when the replica is killed
# (about 2 s of work here; 224x64 would leave a fast machine ~0.5 s to notice the job and kill it)
OPTIONS = {**FAST, "size": "448x128"}


def test_retention_deletes_only_finished_jobs_past_it(store):
    check_delete_expired(store)


def test_a_killed_replica_s_job_is_finished_by_another_sharing_the_database(tmp_path: Path, database_url) -> None:
    store = JobStore(database_url)
    with store.engine.begin() as conn:
        conn.execute(JobRecord.__table__.delete())
    shared = {"EGOMOTION_DATABASE_URL": database_url, "EGOMOTION_RESULTS_DIR": str(tmp_path / "results"),
              "EGOMOTION_JOB_LEASE_S": "3", "EGOMOTION_CONCURRENCY": "1"}
    replicas = [ServiceProcess(tmp_path / f"state-{name}", env=shared) for name in ("a", "b")]
    try:
        for replica in replicas:
            replica.start()
        with replicas[0].client() as client:
            response = client.post("/v1/jobs", json={"path": "kitti", "sequence": "06", "options": OPTIONS})
            assert response.status_code == 202, response.text
            job_id = response.json()["id"]
            wait_for(lambda: client.get(f"/v1/jobs/{job_id}").json()["frames_done"] >= 2, 120,
                     what="the job to be mid-run")
        runner_pid = int(store.get(job_id).runner_id.split("-")[-2])  # runner ids are host-pid-random
        running = next(r for r in replicas if r.proc.pid == runner_pid)
        survivor = next(r for r in replicas if r is not running)
        running.kill()  # SIGKILL mid-job: its lease runs out 3 s later
        killed = store.get(job_id)
        assert killed.state == "running" and 2 <= killed.frames_done < killed.frames_total == 50
        with survivor.client() as client:
            done = wait_job(client, job_id, timeout=180)
            assert done["state"] == "succeeded" and done["attempts"] == 2 and done["restarted"] is True
            assert done["frames_done"] == done["frames_total"] == 50
            poses = client.get(f"/v1/jobs/{job_id}/poses").text
            assert [j["id"] for j in client.get("/v1/jobs").json()["items"]] == [job_id]
        assert "interrupted" in survivor.log_tail(20000)
    finally:
        for replica in replicas:
            replica.stop()
        store.close()
    out = tmp_path / "cli"
    assert egomotion_main(["run", "--data", str(SAMPLE_DATA_ROOT / "kitti"), "--sequence", "06",
                           "--out", str(out), "--size", OPTIONS["size"], "--hypotheses", str(OPTIONS["hypotheses"]),
                           "--quiet"]) == 0
    assert poses == (out / "poses.txt").read_text()  # the taken-over run is the same run
