"""Keeping an in-process worker alive: ``egomotion serve`` runs its stream worker under a ``WorkerSupervisor``.

A worker stops on its own when its processing loop stalls (``run_worker`` returns ``STALLED``) or when it fails
(no router, a bug). A process of its own (``egomotion worker``) then exits and its supervisor (Docker's restart
policy, systemd) starts it again; a worker inside another process has this class instead: it starts a new
``Worker`` (a new Estimator, the wedged thread left behind) after a pause that doubles up to ``max_backoff_s``, and
says in ``check()`` whether one serves now, for ``/readyz`` and the image's health check.
"""
from __future__ import annotations

import logging
import threading
from typing import Any, Callable

from egomotion.estimator import Estimator
from egomotion.settings.streaming import WorkerSettings

from .worker import STALLED, Worker, run_worker

log = logging.getLogger("egomotion.worker")


class WorkerSupervisor:
    """Run a worker in a thread of this process until ``stop`` is set, starting a new one whenever it stops."""

    def __init__(self, settings: WorkerSettings, stop: threading.Event, session: Any = None,
                 estimator_factory: Callable[[], Estimator | None] | None = None, backoff_s: float = 1.0,
                 max_backoff_s: float = 30.0) -> None:
        self.settings = settings
        self.stop = stop
        self.session = session
        self.estimator_factory = estimator_factory or (lambda: None)  # None: built from the settings
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.restarts = 0
        self.last_failure: str | None = None
        self.current: Worker | None = None
        self._served = False
        self._thread: threading.Thread | None = None

    def start(self) -> "WorkerSupervisor":
        self._thread = threading.Thread(target=self.run, name="egomotion-stream-worker", daemon=True)
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def run(self) -> None:
        """The supervising loop (``start()`` runs it in a thread)."""
        backoff = self.backoff_s
        while not self.stop.is_set():
            self.current = None
            self._served = False
            try:
                code = run_worker(self.settings, self.stop, self.estimator_factory(), self._serving, self.session)
                failure = (f"processing loop stalled for over {self.settings.heartbeat_timeout_s:g} s"
                           if code == STALLED else None)
            except Exception as exc:  # no router, a bad setting, a bug: try again later
                failure = f"{type(exc).__name__}: {exc}"
            self.current = None
            if self.stop.is_set():
                break
            self.last_failure = failure or "worker stopped"
            self.restarts += 1
            if self._served:  # it did serve: a new failure, not the same one again
                backoff = self.backoff_s
            log.error("stream worker stopped (%s); starting a new one in %.0f s", self.last_failure, backoff)
            if self.stop.wait(backoff):
                break
            backoff = min(backoff * 2, self.max_backoff_s)

    def _serving(self, worker: Worker) -> None:
        self.current = worker
        self._served = True

    def check(self) -> tuple[bool, str]:
        """(True, who serves) while a worker is serving with a live processing loop, else (False, why not)."""
        worker = self.current
        restarts = f", {self.restarts} restart(s), last: {self.last_failure}" if self.restarts else ""
        if worker is None:
            return False, f"no stream worker serving{restarts}"
        if worker.stalled:
            return False, f"stream worker {worker.worker_id}: processing loop stalled{restarts}"
        return True, f"stream worker {worker.worker_id} serving{restarts}"
