"""Job changes for the events streams: a stream sleeps until one of its jobs changes, instead of polling.

The store reports every committed change of a job row (``JobStore.on_change``) from whatever thread made it
(the executor's, a request's); each waiting stream is woken on its own event loop. Changes made by another
replica sharing the database are not seen here: streams also look every ``fallback_s`` seconds.
"""
from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterable


class ChangeFeed:
    """Wakes the events streams waiting on a job when that job changes."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._waiters: dict[str, set[tuple[asyncio.AbstractEventLoop, asyncio.Event]]] = {}

    def changed(self, job_id: str) -> None:
        """Job ``job_id`` changed (called by the store, any thread)."""
        with self._lock:
            waiters = list(self._waiters.get(job_id, ()))
        for loop, event in waiters:
            try:
                loop.call_soon_threadsafe(event.set)
            except RuntimeError:  # that stream's loop is closed: nobody to wake
                pass

    def watch(self, job_ids: Iterable[str]) -> "_Watch":
        """A registration that collects changes of ``job_ids`` from now on (a context manager)."""
        return _Watch(self, list(job_ids))

    def _add(self, job_ids: list[str], entry: tuple[asyncio.AbstractEventLoop, asyncio.Event]) -> None:
        with self._lock:
            for job_id in job_ids:
                self._waiters.setdefault(job_id, set()).add(entry)

    def _remove(self, job_ids: list[str], entry: tuple[asyncio.AbstractEventLoop, asyncio.Event]) -> None:
        with self._lock:
            for job_id in job_ids:
                waiting = self._waiters.get(job_id)
                if waiting is not None:
                    waiting.discard(entry)
                    if not waiting:
                        del self._waiters[job_id]

    @property
    def waiting(self) -> int:
        """How many jobs have a stream waiting on them."""
        with self._lock:
            return len(self._waiters)


class _Watch:
    """One stream's registration: ``wait_for`` returns at the first change since the last one it returned for."""

    def __init__(self, feed: ChangeFeed, job_ids: list[str]) -> None:
        self.feed, self.job_ids = feed, job_ids
        self.event = asyncio.Event()
        self._entry = (asyncio.get_running_loop(), self.event)

    def __enter__(self) -> "_Watch":
        self.feed._add(self.job_ids, self._entry)
        return self

    def __exit__(self, *exc) -> None:
        self.feed._remove(self.job_ids, self._entry)

    async def wait_for(self, timeout: float) -> bool:
        try:
            await asyncio.wait_for(self.event.wait(), timeout)
            return True
        except asyncio.TimeoutError:
            return False
        finally:
            self.event.clear()
