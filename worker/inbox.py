"""The frames a worker received and has not served yet: one bounded queue per vehicle, filled by zenoh callbacks.

A zenoh callback only copies the payload in (``put``) and schedules the vehicle on the work queue once; the
processing thread takes the vehicle's frames in its turn (``take``). Memory is bounded twice: beyond ``max_queue``
waiting frames the oldest keeps only its header (to be answered ``skipped``), and beyond ``MAX_REPORTS`` such
headers the oldest is dropped and counted (``dropped_unreported``), so a stalled loop cannot grow a queue without end.
"""
from __future__ import annotations

import queue
import threading
from collections import Counter, deque
from dataclasses import dataclass

from egomotion.protocol.envelope import header_prefix

# Headers (~1 KB each, 64 KiB at most) of frames to report as skipped / oversized that one vehicle's inbox keeps.
MAX_REPORTS = 1024


@dataclass
class Pending:
    """A received frame waiting for the processing thread."""

    payload: bytes  # the whole message, or only its header prefix when it will not be processed
    received: float  # worker clock, UNIX seconds
    oversize: int | None = None  # the real size of a message over the limit
    overflow: bool = False  # pushed out of a full inbox: to be reported as skipped

    @property
    def flagged(self) -> bool:
        """True when the frame is only to be reported (oversized or pushed out), never processed."""
        return self.overflow or self.oversize is not None


class Inbox:
    """Per-vehicle queues of ``Pending`` frames (thread-safe); schedules a vehicle as ``("frames", vehicle)`` on
    ``work`` when it gets frames and is not scheduled yet."""

    def __init__(self, work: queue.Queue, max_queue: int, max_bytes: int, stats: Counter[str]) -> None:
        self.work = work
        self.max_queue = max_queue
        self.max_bytes = max_bytes
        self.stats = stats
        self._lock = threading.Lock()
        self._boxes: dict[str, deque[Pending]] = {}
        self._scheduled: set[str] = set()

    def put(self, vehicle: str, data: bytes, received: float) -> None:
        """Keep one received message (only its header when it is over ``max_bytes``); runs on a zenoh thread."""
        item = Pending(data, received)
        if len(data) > self.max_bytes:
            item = Pending(header_prefix(data), received, oversize=len(data))
        with self._lock:
            box = self._boxes.setdefault(vehicle, deque())
            box.append(item)
            waiting = [p for p in box if not p.flagged]
            if len(waiting) > self.max_queue:  # memory bound: keep only the oldest one's header
                oldest = waiting[0]
                oldest.payload, oldest.overflow = header_prefix(oldest.payload), True
            if len(box) > self.max_queue + MAX_REPORTS:  # a bound on the headers kept to report too:
                flagged = next(p for p in box if p.flagged)  # a stalled loop must not grow it without end
                box.remove(flagged)
                self.stats["dropped_unreported"] += 1
            if vehicle not in self._scheduled:
                self._scheduled.add(vehicle)
                self.work.put(("frames", vehicle))

    def take(self, vehicle: str, one: bool) -> list[Pending]:
        """The vehicle's pending frames for this turn: all of them, or (``one``) the flagged ones up to and with
        the first frame to process; the vehicle is scheduled again while frames remain."""
        with self._lock:
            box = self._boxes.get(vehicle, deque())
            if one:
                taken = []
                while box:  # flagged frames are reported at once, then one frame is processed
                    taken.append(box.popleft())
                    if not taken[-1].flagged:
                        break
            else:
                taken = list(box)
                box.clear()
            if box:
                self.work.put(("frames", vehicle))
            else:
                self._scheduled.discard(vehicle)
                self._boxes.pop(vehicle, None)
        return taken

    def drop_received_until(self, vehicle: str, at: float) -> list[Pending]:
        """Remove and return the vehicle's frames received up to ``at`` (the vehicle left this worker then)."""
        with self._lock:
            box = self._boxes.get(vehicle, deque())
            dropped = [p for p in box if p.received <= at]
            kept = deque(p for p in box if p.received > at)
            if kept:
                self._boxes[vehicle] = kept
            else:
                self._boxes.pop(vehicle, None)
        return dropped

    def pending(self) -> int:
        """How many frames wait, all vehicles together."""
        return self.backlog()[0]

    def backlog(self) -> tuple[int, int]:
        """(frames waiting, all vehicles together; the most waiting for one vehicle)."""
        with self._lock:
            sizes = [len(box) for box in self._boxes.values()]
        return sum(sizes), max(sizes, default=0)
