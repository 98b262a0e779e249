"""The job store: one ``jobs`` table through SQLAlchemy (SQLite file by default, PostgreSQL by URL).

The store is the queue: a job is accepted once its row is committed, and every state change is one
conditional UPDATE, so a process killed at any moment leaves each job either queued, running (taken over
on restart, see :meth:`JobStore.recover`) or finished, never lost.
"""
from __future__ import annotations

import logging
from datetime import datetime, timedelta, timezone
from typing import Any, Callable, Iterable

from sqlalchemy import (JSON, Boolean, DateTime, Float, Integer, String, Text, UniqueConstraint, create_engine,
                        delete, event, func, select, text, update)
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, sessionmaker

from egomotion.protocol.jobs import TERMINAL_STATES  # a job in one of these never changes again

log = logging.getLogger(__name__)


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def attempts_exhausted(attempts: int) -> str:
    """The ``error`` of a job failed for being interrupted on every one of its attempts."""
    return (f"the job was interrupted on each of its {attempts} attempts (its process died or the server stopped "
            f"while running it): not run again (max_attempts {attempts})")


def as_utc(value: datetime | None) -> datetime | None:
    """SQLite hands datetimes back naive; they were written in UTC."""
    if value is None or value.tzinfo is not None:
        return value
    return value.replace(tzinfo=timezone.utc)


class Base(DeclarativeBase):
    pass


class JobRecord(Base):
    """One sequence job. ``owner`` is a digest of the API key that made it, never the key."""

    __tablename__ = "jobs"
    __table_args__ = (UniqueConstraint("owner", "idempotency_key", name="uq_jobs_owner_idempotency_key"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    owner: Mapped[str] = mapped_column(String(64), index=True)
    state: Mapped[str] = mapped_column(String(16), index=True)
    source: Mapped[str] = mapped_column(String(8))
    sequence: Mapped[str] = mapped_column(String(64))  # the KITTI sequence, or the input's own name
    input_kind: Mapped[str | None] = mapped_column(String(16), nullable=True)  # input_kind(); None: kitti (older rows)
    data_path: Mapped[str] = mapped_column(Text)  # dataset root on the server (extracted upload or data root path)
    options: Mapped[dict] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), index=True)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    runner_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    frames_done: Mapped[int] = mapped_column(Integer, default=0)
    frames_total: Mapped[int | None] = mapped_column(Integer, nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    restarted: Mapped[bool] = mapped_column(Boolean, default=False)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    run_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    results: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    idempotency_key: Mapped[str | None] = mapped_column(String(255), nullable=True)
    request_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)


class IdempotencyConflict(Exception):
    """The Idempotency-Key was used before for a different request."""

    def __init__(self, existing: JobRecord) -> None:
        super().__init__(existing.id)
        self.existing = existing


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")  # readers (API) never block the writer (jobs)
    cursor.execute("PRAGMA synchronous=FULL")  # a committed job survives even a power cut
    cursor.execute("PRAGMA busy_timeout=15000")
    cursor.close()


class JobStore:
    """Job rows: create, read, list, and the state transitions the executor makes."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.is_sqlite = url.startswith("sqlite")
        kwargs: dict[str, Any] = {"future": True}
        if self.is_sqlite:
            kwargs["connect_args"] = {"check_same_thread": False, "timeout": 15}
        else:
            kwargs["pool_pre_ping"] = True
        self.engine: Engine = create_engine(url, **kwargs)
        if self.is_sqlite:
            event.listen(self.engine, "connect", _sqlite_pragmas)
        Base.metadata.create_all(self.engine)
        self._add_new_columns()
        self._session = sessionmaker(self.engine, expire_on_commit=False)
        # Told the id of every job whose row changed here (committed): the events streams wake on it.
        self.on_change: Callable[[str], None] | None = None

    def _add_new_columns(self) -> None:
        """Columns added since a store was created (all nullable), added to an older ``jobs`` table in place."""
        from sqlalchemy import inspect
        from sqlalchemy.exc import DBAPIError

        def present() -> set[str]:
            return {column["name"] for column in inspect(self.engine).get_columns(JobRecord.__tablename__)}

        for column in [c for c in JobRecord.__table__.columns if c.name not in present()]:
            kind = column.type.compile(dialect=self.engine.dialect)
            try:
                with self.engine.begin() as conn:
                    conn.execute(text(f"ALTER TABLE {JobRecord.__tablename__} ADD COLUMN {column.name} {kind}"))
            except DBAPIError:
                if column.name not in present():  # not another process adding it at the same moment
                    raise
            log.info("job store: added column %s to an older jobs table", column.name)

    def _changed(self, job_id: str) -> None:
        if self.on_change is not None:
            self.on_change(job_id)

    def close(self) -> None:
        self.engine.dispose()

    def ping(self) -> None:
        """Raise if the database cannot answer."""
        with self.engine.connect() as conn:
            conn.execute(text("SELECT 1"))

    # ---- submission and reads ------------------------------------------------------------------
    def find_idempotent(self, owner: str, key: str) -> JobRecord | None:
        with self._session() as s:
            return s.scalars(select(JobRecord).where(JobRecord.owner == owner,
                                                     JobRecord.idempotency_key == key)).first()

    def create(self, record: JobRecord) -> tuple[JobRecord, bool]:
        """Insert a job (committed before returning). Returns ``(job, created)``: with an Idempotency-Key
        already used by the same owner, the earlier job and ``False`` (or :class:`IdempotencyConflict`
        when that job came from a different request)."""
        now = utcnow()
        record.created_at = record.updated_at = now
        try:
            with self._session() as s, s.begin():
                s.add(record)
            return record, True
        except IntegrityError:
            if record.idempotency_key is None:
                raise
            existing = self.find_idempotent(record.owner, record.idempotency_key)
            if existing is None:
                raise
            if existing.request_hash != record.request_hash:
                raise IdempotencyConflict(existing) from None
            return existing, False

    def get(self, job_id: str) -> JobRecord | None:
        with self._session() as s:
            return s.get(JobRecord, job_id)

    def list(self, owner: str | None, state: str | None, limit: int, offset: int) -> tuple[list[JobRecord], int]:
        """A page of jobs, newest first (``owner=None``: everyone's)."""
        query = select(JobRecord)
        count = select(func.count()).select_from(JobRecord)
        if owner is not None:
            query, count = query.where(JobRecord.owner == owner), count.where(JobRecord.owner == owner)
        if state is not None:
            query, count = query.where(JobRecord.state == state), count.where(JobRecord.state == state)
        query = query.order_by(JobRecord.created_at.desc(), JobRecord.id.desc()).limit(limit).offset(offset)
        with self._session() as s:
            return list(s.scalars(query)), int(s.scalar(count) or 0)

    def count_by_state(self) -> dict[str, int]:
        with self._session() as s:
            rows = s.execute(select(JobRecord.state, func.count()).group_by(JobRecord.state)).all()
        return {state: int(n) for state, n in rows}

    def count_queued(self) -> int:
        return self.count_by_state().get("queued", 0)

    # ---- executor transitions ------------------------------------------------------------------
    def _update(self, job_id: str, *conditions: Any, **values: Any) -> bool:
        values.setdefault("updated_at", utcnow())
        with self._session() as s, s.begin():
            result = s.execute(update(JobRecord).where(JobRecord.id == job_id, *conditions).values(**values))
            changed = result.rowcount == 1
        if changed:
            self._changed(job_id)
        return changed

    def count_active(self, owner: str) -> int:
        """The owner's jobs that are queued or running (what ``max_active_per_user`` bounds)."""
        with self._session() as s:
            return int(s.scalar(select(func.count()).select_from(JobRecord).where(
                JobRecord.owner == owner, JobRecord.state.in_(("queued", "running")))) or 0)

    def _next_fair(self, s) -> str | None:
        """The queued job to run next, in fair share: the owner with the fewest jobs running, then the one served
        longest ago (never served first), then the oldest queued; that owner's oldest queued job. So one user's
        hundred jobs do not hold back another user's one, and each user's own jobs run in submission order."""
        waiting = dict(s.execute(select(JobRecord.owner, func.min(JobRecord.created_at))
                                 .where(JobRecord.state == "queued").group_by(JobRecord.owner)).all())
        if not waiting:
            return None
        owners = list(waiting)
        running = dict(s.execute(select(JobRecord.owner, func.count()).where(
            JobRecord.state == "running", JobRecord.owner.in_(owners)).group_by(JobRecord.owner)).all())
        served = dict(s.execute(select(JobRecord.owner, func.max(JobRecord.started_at)).where(
            JobRecord.owner.in_(owners), JobRecord.started_at.is_not(None)).group_by(JobRecord.owner)).all())
        never = datetime.min.replace(tzinfo=timezone.utc)
        owner = min(owners, key=lambda o: (running.get(o, 0), as_utc(served.get(o)) or never,
                                           as_utc(waiting[o]) or never, o))
        return s.scalar(select(JobRecord.id).where(JobRecord.state == "queued", JobRecord.owner == owner)
                        .order_by(JobRecord.created_at, JobRecord.id).limit(1))

    def claim_next(self, runner_id: str) -> JobRecord | None:
        """Take the next queued job in fair share (:meth:`_next_fair`), atomically, so two executors never run
        the same job."""
        for _ in range(5):  # another executor may win the race for the row
            with self._session() as s:
                job_id = self._next_fair(s)
            if job_id is None:
                return None
            now = utcnow()
            if self._update(job_id, JobRecord.state == "queued", state="running", runner_id=runner_id,
                            started_at=now, heartbeat_at=now, attempts=JobRecord.attempts + 1,
                            frames_done=0, error=None):
                return self.get(job_id)
        return None

    def progress(self, job_id: str, runner_id: str, frames_done: int, frames_total: int) -> bool | None:
        """Record progress and the heartbeat. Returns whether a cancel was requested, or ``None`` when
        this runner no longer holds the job (taken over after a lost lease)."""
        if not self._update(job_id, JobRecord.runner_id == runner_id, JobRecord.state == "running",
                            frames_done=frames_done, frames_total=frames_total, heartbeat_at=utcnow()):
            return None
        job = self.get(job_id)
        return bool(job and job.cancel_requested)

    def heartbeat(self, job_ids: Iterable[str], runner_id: str) -> None:
        ids = list(job_ids)
        if not ids:
            return
        with self._session() as s, s.begin():
            s.execute(update(JobRecord).where(JobRecord.id.in_(ids), JobRecord.runner_id == runner_id,
                                              JobRecord.state == "running").values(heartbeat_at=utcnow()))

    def finish(self, job_id: str, runner_id: str, state: str, *, error: str | None = None,
               results: dict | None = None, run_s: float | None = None, frames_done: int | None = None) -> bool:
        values: dict[str, Any] = {"state": state, "error": error, "results": results, "run_s": run_s,
                                  "finished_at": utcnow(), "runner_id": None}
        if frames_done is not None:
            values["frames_done"] = frames_done
        return self._update(job_id, JobRecord.runner_id == runner_id, JobRecord.state == "running", **values)

    def requeue(self, job_id: str, runner_id: str) -> bool:
        """Give a running job back to the queue (graceful shutdown); it restarts on the next start."""
        return self._update(job_id, JobRecord.runner_id == runner_id, JobRecord.state == "running",
                            state="queued", runner_id=None, restarted=True, frames_done=0)

    def request_cancel(self, job_id: str) -> JobRecord | None:
        """Queued -> cancelled at once; running -> ``cancel_requested`` (the runner stops at the next frame)."""
        now = utcnow()
        if not self._update(job_id, JobRecord.state == "queued", state="cancelled", finished_at=now,
                            cancel_requested=True):
            self._update(job_id, JobRecord.state == "running", cancel_requested=True)
        return self.get(job_id)

    def recover(self, *, all_running: bool, lease_s: float, max_attempts: int | None = None) -> list[str]:
        """Jobs left ``running`` by a dead process: queued again (``restarted``), cancelled if a cancel was
        asked, or failed once they have been interrupted on ``max_attempts`` attempts (a job that takes its
        process down must not come back on every start). ``all_running`` (a single-process SQLite store at
        start) takes every one; otherwise only those whose heartbeat is older than ``lease_s``."""
        now = utcnow()
        stale = now - timedelta(seconds=lease_s)
        with self._session() as s:
            query = select(JobRecord).where(JobRecord.state == "running")
            jobs = [j for j in s.scalars(query) if all_running or (as_utc(j.heartbeat_at) or stale) <= stale]
        recovered = []
        for job in jobs:
            condition = [JobRecord.state == "running", JobRecord.runner_id == job.runner_id]
            if job.cancel_requested:
                done = self._update(job.id, *condition, state="cancelled", finished_at=now, runner_id=None)
            elif max_attempts is not None and job.attempts >= max_attempts:
                done = self._update(job.id, *condition, state="failed", finished_at=now, runner_id=None,
                                    error=attempts_exhausted(job.attempts))
            else:
                done = self._update(job.id, *condition, state="queued", runner_id=None, restarted=True,
                                    frames_done=0)
            if done:
                recovered.append(job.id)
                outcome = "cancelled as asked" if job.cancel_requested else "queued to restart" \
                    if max_attempts is None or job.attempts < max_attempts else "failed: no attempts left"
                log.warning("job %s was interrupted (attempt %d); %s", job.id, job.attempts, outcome,
                            extra={"job_id": job.id})
        return recovered

    def delete_expired(self, older_than_s: float, limit: int = 500) -> list[str]:
        """Delete the records of up to ``limit`` finished jobs (succeeded, failed or cancelled) that finished more
        than ``older_than_s`` ago, oldest first; returns their ids, for the caller to remove their folders. A job
        that is not finished is never deleted, whatever its age."""
        cutoff = utcnow() - timedelta(seconds=older_than_s)
        with self._session() as s:  # compared here, not in SQL: SQLite keeps the times as text (as in recover)
            rows = s.execute(select(JobRecord.id, JobRecord.finished_at)
                             .where(JobRecord.state.in_(TERMINAL_STATES), JobRecord.finished_at.is_not(None))
                             .order_by(JobRecord.finished_at).limit(limit)).all()
        # another replica may have deleted one first: delete_finished then says False
        return [job_id for job_id, finished_at in rows if as_utc(finished_at) < cutoff and self.delete_finished(job_id)]

    def delete_finished(self, job_id: str) -> bool:
        """Delete the record of a finished job; False when there is none, or the job is queued or running."""
        with self._session() as s, s.begin():
            deleted = s.execute(delete(JobRecord).where(JobRecord.id == job_id,
                                                        JobRecord.state.in_(TERMINAL_STATES))).rowcount == 1
        if deleted:
            self._changed(job_id)
        return deleted

