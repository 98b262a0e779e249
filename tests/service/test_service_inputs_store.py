"""A job store from before jobs said their input kind: its ``jobs`` table gains the column in place (a real SQLite
file), its jobs answer as the KITTI jobs they were, and new jobs keep their kind."""
from __future__ import annotations

from pathlib import Path

from sqlalchemy import create_engine, inspect, text

from egomotion.protocol.jobs import JobOptions
from service.api.queueing import new_record
from service.job_view import job_model
from service.security import Principal
from service.store import JobStore


def test_an_older_store_gains_the_input_kind_and_its_jobs_read_as_kitti(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'jobs.db'}"
    store = JobStore(url)
    owner = Principal("owner-digest", False)
    store.create(new_record(owner, "a" * 32, "path", "06", "kitti", tmp_path / "kitti", JobOptions(), 10, None, "h1"))
    store.close()
    engine = create_engine(url)
    with engine.begin() as conn:  # the table as a store of before made it
        conn.execute(text("ALTER TABLE jobs DROP COLUMN input_kind"))
    assert "input_kind" not in {c["name"] for c in inspect(engine).get_columns("jobs")}
    engine.dispose()

    store = JobStore(url)
    try:
        assert "input_kind" in {c["name"] for c in inspect(store.engine).get_columns("jobs")}
        old = store.get("a" * 32)
        assert old.input_kind is None and job_model(old).input == "kitti" and job_model(old).sequence == "06"
        store.create(new_record(owner, "b" * 32, "upload", "drive", "bag", tmp_path / "drive", JobOptions(), 5, None,
                                "h2"))
        assert job_model(store.get("b" * 32)).input == "bag"
    finally:
        store.close()
    JobStore(url).close()  # opening a store that has the column again changes nothing
