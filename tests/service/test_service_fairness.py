"""Fair share, per-user quota and events streams that wake on change.

Fair share and the quota over real HTTP (``python -m service``, SQLite); the events stream's database reads on a
real SQLite store, counted while its job does not change.
"""
from __future__ import annotations

import asyncio
import types

import pytest

from service_harness import FAST, OTHER_KEY, USER_KEY, ServiceProcess, wait_job

SHORT = {**FAST, "max_frames": 3}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with ServiceProcess(tmp_path_factory.mktemp("service"), env={"EGOMOTION_MAX_ACTIVE_PER_USER": "4"}) as service:
        yield service


def _submit(client, options: dict):
    return client.post("/v1/jobs", json={"path": "kitti", "sequence": "06", "options": options})


def test_one_users_backlog_does_not_hold_back_another_user(server) -> None:
    with server.client(USER_KEY) as busy, server.client(OTHER_KEY) as other:
        first = _submit(busy, {"size": "native", "hypotheses": 300, "max_frames": 20}).json()  # runs for seconds
        backlog = [_submit(busy, SHORT).json() for _ in range(3)]
        assert _submit(busy, SHORT).status_code == 429  # the quota: 4 queued or running
        answer = _submit(busy, SHORT)
        assert answer.json()["type"].endswith("quota-exceeded") and "max_active_per_user" in answer.json()["detail"]
        late = _submit(other, SHORT).json()  # another user is not refused, and runs next
        jobs = [wait_job(busy, j["id"]) for j in (first, *backlog)]
        theirs = wait_job(other, late["id"])
    assert all(j["state"] == "succeeded" for j in (*jobs, theirs))
    starts = sorted([(j["started_at"], "busy") for j in jobs] + [(theirs["started_at"], "other")])
    assert [who for _, who in starts][:2] == ["busy", "other"], starts  # right after the job that was running
    assert [j["started_at"] for j in jobs[1:]] == sorted(j["started_at"] for j in jobs[1:])  # own jobs in order


def test_the_events_stream_reads_the_database_only_on_change(tmp_path) -> None:
    from service.changes import ChangeFeed
    from service.store import JobRecord, JobStore

    class CountingStore(JobStore):
        reads = 0

        def get(self, job_id):
            CountingStore.reads += 1
            return super().get(job_id)

    from service.job_events import job_event_stream

    store = CountingStore(f"sqlite:///{tmp_path / 'jobs.sqlite3'}")
    store.create(JobRecord(id="j1", owner="o", state="queued", source="path", sequence="06", data_path="/x",
                           options={}, frames_total=5, frames_done=0, attempts=0, restarted=False,
                           cancel_requested=False))
    feed = ChangeFeed()
    store.on_change = feed.changed
    ctx = types.SimpleNamespace(store=store, changes=feed)

    class Connected:
        async def is_disconnected(self) -> bool:
            return False

    async def follow() -> list[str]:
        events, stream = [], job_event_stream(ctx, Connected(), ["j1"])
        events.append(await stream.__anext__())  # the first event: the job as it is
        reads_before = CountingStore.reads
        waiting = asyncio.ensure_future(stream.__anext__())
        await asyncio.sleep(2.0)  # nothing changes: the old loop read the row 8 times meanwhile
        assert CountingStore.reads == reads_before, CountingStore.reads - reads_before
        await asyncio.to_thread(store.claim_next, "runner")  # a change made in another thread wakes it
        events.append(await asyncio.wait_for(waiting, 5))
        await stream.aclose()
        return events

    events = asyncio.run(follow())
    assert '"state":"queued"' in events[0] and '"state":"running"' in events[1]
    assert feed.waiting == 0  # the stream's registration is gone with it
    store.close()
