"""The in-process executor: a bounded pool of job threads fed from the store's queue.

The queue is the ``jobs`` table itself (oldest queued first), so what is queued survives any crash. One
dispatcher thread claims jobs while a slot is free, keeps the heartbeats of its running jobs, and takes over
jobs whose heartbeat went stale (a replica that died). With ``executor = "ray"`` the same threads drive Ray
(``service.ray_executor``): the concurrency is then the number of jobs spread over the cluster at once.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor

from egomotion.protocol.jobs import JobOptions
from egomotion.settings.service import ServiceSettings

from .errors import hide_paths
from .metrics import ServiceMetrics
from .job_errors import JobProcessDied, describe_error, is_user_error
from .job_process import JobCall, run_in_process
from .store import JobRecord, JobStore, as_utc, attempts_exhausted, utcnow

log = logging.getLogger(__name__)

PROGRESS_EVERY_S = 0.2  # how often a running job's progress (and heartbeat) is written to the store
class JobExecutor:
    """Runs queued jobs, at most ``settings.concurrency`` at a time."""

    def __init__(self, store: JobStore, settings: ServiceSettings, metrics: ServiceMetrics) -> None:
        self.store, self.settings, self.metrics = store, settings, metrics
        self.runner_id = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self._pool = ThreadPoolExecutor(max_workers=settings.concurrency, thread_name_prefix="egomotion-job")
        self._active: dict[str, threading.Event] = {}  # running here -> its cancel event
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self.startup_error: str | None = None
        self._started = threading.Event()

    # ---- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="egomotion-dispatcher", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        """Stop claiming, interrupt running jobs at their next frame and give them back to the queue."""
        self._stopping.set()
        self._wake.set()
        with self._lock:
            for event in self._active.values():
                event.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._pool.shutdown(wait=True, cancel_futures=True)
        if self.settings.executor == "local":
            from .job_process import close_standbys

            close_standbys()
        if self.settings.executor == "ray" and self._started.is_set():
            from .ray_executor import disconnect

            disconnect()

    def wake(self) -> None:
        """A job was queued: look at the queue now rather than at the next poll."""
        self._wake.set()

    def cancel(self, job_id: str) -> None:
        """Stop a job running in this process at its next frame (the store holds the request too)."""
        with self._lock:
            event = self._active.get(job_id)
        if event is not None:
            event.set()

    @property
    def running(self) -> list[str]:
        with self._lock:
            return list(self._active)

    def ready(self) -> tuple[bool, str | None]:
        if self.startup_error:
            return False, self.startup_error
        if self._thread is None or not self._thread.is_alive():
            return False, "the dispatcher thread is not running"
        if not self._started.is_set():
            return False, f"{self.settings.executor} executor is starting"
        return True, None

    # ---- dispatcher ----------------------------------------------------------------------------
    def _prepare(self) -> bool:
        if self.settings.executor == "ray":
            try:
                from .ray_executor import connect

                connect(self.settings)
            except Exception as exc:  # reported by /readyz; jobs stay queued
                self.startup_error = f"Ray is not available: {describe_error(exc)}"
                log.error(self.startup_error)
                return False
        else:
            from .job_process import warm_up

            warm_up(self.settings)  # the first job starts as fast as the others
        self._started.set()
        return True

    def _loop(self) -> None:
        if not self._prepare():
            return
        sweep_every = min(self.settings.job_lease_s / 3, 5.0)
        retention = self.settings.job_retention_s
        # expired jobs are looked for a few times per retention period, at most once a minute
        retention_every = None if retention is None else min(60.0, max(0.5, retention / 4))
        last_sweep = last_retention = 0.0
        while not self._stopping.is_set():
            try:
                if retention_every is not None and time.monotonic() - last_retention >= retention_every:
                    self._delete_expired(retention)
                    last_retention = time.monotonic()
                if time.monotonic() - last_sweep >= sweep_every:
                    self.store.heartbeat(self.running, self.runner_id)
                    if self.store.recover(all_running=False, lease_s=self.settings.job_lease_s,
                                          max_attempts=self.settings.max_attempts):
                        continue  # taken-over jobs are queued: claim them now
                    last_sweep = time.monotonic()
                with self._lock:
                    free = self.settings.concurrency - len(self._active)
                job = self.store.claim_next(self.runner_id) if free > 0 else None
            except Exception:  # database hiccup: /readyz reports it; retry at the next poll
                log.exception("dispatcher could not reach the job store")
                job = None
            if job is not None:
                with self._lock:
                    self._active[job.id] = threading.Event()
                self._pool.submit(self._run, job)
                continue
            self._wake.wait(timeout=1.0)
            self._wake.clear()

    def _delete_expired(self, retention_s: float) -> None:
        """Finished jobs past the retention: their records first (the API then answers 404 for them), then their
        folders (inputs, results, frames)."""
        from .runner import remove_job_files

        for job_id in self.store.delete_expired(retention_s):
            remove_job_files(self.settings, job_id)
            log.info("job %s deleted: finished more than %g s ago (job_retention_s)", job_id, retention_s,
                     extra={"job_id": job_id})

    # ---- one job -------------------------------------------------------------------------------
    def _run(self, job: JobRecord) -> None:
        from egomotion.logs import log_context

        with log_context(job_id=job.id):  # every line the pipeline logs for this job carries its id
            self._run_logged(job)

    def _run_logged(self, job: JobRecord) -> None:
        from egomotion.odometry import Cancelled

        from .runner import job_paths, run_job

        extra = {"job_id": job.id}
        with self._lock:
            cancel_event = self._active[job.id]
        asked = {"cancel": bool(job.cancel_requested), "lost": False}
        started = time.perf_counter()
        created, begun = as_utc(job.created_at), as_utc(job.started_at) or utcnow()
        if created is not None:
            self.metrics.queue_wait.observe(max((begun - created).total_seconds(), 0.0))
        log.info("job %s started (attempt %d, %s)", job.id, job.attempts, "restarted" if job.restarted else "first",
                 extra=extra)

        written = {"at": 0.0}

        def progress(done: int, total: int, latency_s: float | None) -> None:
            if latency_s is not None:  # an adaptation job reports seconds of training, not frames
                self.metrics.frames.inc()
                self.metrics.frame_latency.observe(latency_s)
            # At most every PROGRESS_EVERY_S (and the last frame): a committed, fsynced row per frame cost the
            # job's CPU on small machines; cancels and lost leases are still seen within that time.
            if done < total and time.monotonic() - written["at"] < PROGRESS_EVERY_S:
                return
            written["at"] = time.monotonic()
            answer = self.store.progress(job.id, self.runner_id, done, total)
            if answer is None:
                asked["lost"] = True
            elif answer:
                asked["cancel"] = True

        def should_cancel() -> bool:
            return cancel_event.is_set() or asked["cancel"] or asked["lost"] or self._stopping.is_set()

        def in_thread_progress(done: int, total: int, motion) -> None:
            progress(done, total, None if motion is None else
                     float(getattr(motion, "timings_ms", {}).get("total", 0.0)) / 1e3)

        def started_in(pid: int) -> None:
            log.info("job %s attempt %d runs in process %d", job.id, job.attempts, pid, extra=extra)

        state, error, results = "succeeded", None, None
        try:
            if self.settings.executor == "ray":  # the driver needs this process's Ray connection; actors isolate
                results = run_job(job.id, job.data_path, job.sequence, JobOptions(**job.options), self.settings,
                                  in_thread_progress, should_cancel)
            else:
                results = run_in_process(JobCall(job.id, job.data_path, job.sequence, dict(job.options),
                                                 self.settings), progress, should_cancel, started_in)
        except Cancelled:
            state = "cancelled"
        except JobProcessDied as exc:
            if job.attempts < self.settings.max_attempts and not asked["lost"]:
                self._release(job.id)
                self.store.requeue(job.id, self.runner_id)
                log.warning("job %s: %s on attempt %d; queued again", job.id, exc, job.attempts, extra=extra)
                return
            state, error = "failed", f"{exc} on attempt {job.attempts}; {attempts_exhausted(job.attempts)}"
            log.warning("job %s failed: %s", job.id, error, extra=extra)
        except Exception as exc:
            state, error = "failed", hide_paths(describe_error(exc), self.settings,
                                                {job_paths(self.settings, job.id).input: "<archive>"})
            log.warning("job %s failed: %s", job.id, error, exc_info=not is_user_error(exc), extra=extra)
        finally:
            self._release(job.id)
        run_s = time.perf_counter() - started

        if state == "cancelled" and not (asked["cancel"] or self.store_cancel_requested(job.id)):
            if not asked["lost"]:  # interrupted by shutdown: run again on the next start
                self.store.requeue(job.id, self.runner_id)
                log.info("job %s interrupted by shutdown; queued again", job.id, extra=extra)
            return
        if self.store.finish(job.id, self.runner_id, state, error=error, results=results, run_s=run_s):
            self.metrics.jobs_finished.labels(state).inc()
            self.metrics.job_duration.labels(state).observe(run_s)
            log.info("job %s %s in %.1f s", job.id, state, run_s, extra=extra)

    def _release(self, job_id: str) -> None:
        """The job's slot is free again (idempotent)."""
        with self._lock:
            self._active.pop(job_id, None)
        self._wake.set()

    def store_cancel_requested(self, job_id: str) -> bool:
        job = self.store.get(job_id)
        return bool(job and job.cancel_requested)
