"""Liveness that follows the processing loop: its heartbeat, and a watchdog that acts once it stays silent."""
from __future__ import annotations

import logging
import threading
import time
from typing import Callable

log = logging.getLogger("egomotion.worker")


class Heartbeat:
    """The processing loop's heartbeat (``beat`` each time it comes round) and the stall the watchdog found."""

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self._beat = time.monotonic()
        self._stalled_at: float | None = None  # when the watchdog found the loop silent (monotonic)

    def beat(self) -> None:
        self._beat = time.monotonic()

    def age_s(self) -> float:
        """Seconds since the processing loop last came round."""
        return time.monotonic() - self._beat

    @property
    def stalled(self) -> bool:
        """True once the loop stayed silent for ``timeout_s`` (final: a wedged thread cannot be stopped)."""
        return self._stalled_at is not None

    def watch(self, stop: threading.Event, on_stall: Callable[[], None], worker_id: str) -> None:
        """The watchdog thread's loop until ``stop``: call ``on_stall`` once when the loop stays silent."""
        while not stop.wait(min(0.25, self.timeout_s / 4)):
            age = self.age_s()
            if age <= self.timeout_s or self.stalled:
                continue
            self._stalled_at = time.monotonic()
            log.error("processing loop silent for %.1f s (heartbeat_timeout_s %.1f): withdrawing the worker token",
                      age, self.timeout_s, extra={"worker_id": worker_id})
            on_stall()
