"""A vehicle's whole conversation on one zenoh session: frames out, their results in, end-to-end latency."""
from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from egomotion.camera import Camera
from egomotion.images import read_image
from egomotion.protocol import keys
from egomotion.settings.streaming import StreamSettings

from .frame_publisher import FramePublisher
from .result_subscriber import ResultSubscriber
from .stream_errors import NoWorkerError, ResultTimeout
from .stream_result import StreamResult
from .stream_session import SessionOwner, stream_settings


class VehicleClient(SessionOwner):
    """A vehicle's whole conversation on one zenoh session: publish frames, receive their results, measure latency."""

    def __init__(self, vehicle_id: str, camera: Camera, settings: StreamSettings | None = None, session: Any = None,
                 callback: Callable[[StreamResult], None] | None = None, **publisher_options: Any) -> None:
        super().__init__(stream_settings(settings), session)
        self._sent: dict[int, float] = {}  # seq -> perf_counter when handed to the SDK
        self._sent_lock = threading.Lock()
        # subscribe before publishing anything, so that no result can be missed
        self.results = ResultSubscriber(vehicle_id, self.settings, self.session, callback=callback)
        self.results.on_result.insert(0, self._stamp)
        self.publisher = FramePublisher(vehicle_id, camera, self.settings, self.session, **publisher_options)
        self.vehicle_id = self.publisher.vehicle_id

    def _stamp(self, result: StreamResult) -> None:
        with self._sent_lock:
            sent = self._sent.get(result.seq) if result.seq is not None else None
        if sent is not None:
            result.latency_s = time.perf_counter() - sent

    @property
    def has_worker(self) -> bool:
        """A worker subscribes to this vehicle's frames, and the SDK knows which worker owns it."""
        workers = self.results.workers
        return self.publisher.has_worker and (workers is None or workers.owner(self.vehicle_id) is not None)

    def wait_for_worker(self, timeout: float | None = None) -> None:
        """Block until a worker serves this vehicle and its token is known (results are trusted from it only)."""
        timeout = self.settings.worker_wait_s if timeout is None else timeout
        started = time.monotonic()
        self.publisher.wait_for_worker(timeout)
        workers = self.results.workers
        if workers is not None and not workers.wait_for_any(max(0.0, timeout - (time.monotonic() - started))):
            raise NoWorkerError(f"a subscriber serves vehicle {self.vehicle_id!r} but no worker token is visible "
                                f"on {keys.WORKER_TOKENS} after {timeout:g} s (a router ACL that hides them?)")

    def send(self, left: np.ndarray, right: np.ndarray, capture_time: float | None = None) -> int:
        """Publish one pair (latency is measured from this call); returns its sequence number."""
        started = time.perf_counter()
        seq, payload = self.publisher.encode(left, right, capture_time)
        with self._sent_lock:
            self._sent[seq] = started
            if len(self._sent) > 100_000:  # bounded: forget the oldest
                self._sent.pop(next(iter(self._sent)))
        self.publisher.publish(payload)
        return seq

    def send_files(self, left_path: str | Path, right_path: str | Path, capture_time: float | None = None) -> int:
        return self.send(read_image(left_path), read_image(right_path), capture_time)

    def result(self, seq: int, timeout: float | None = None) -> StreamResult:
        """Wait for the result of ``seq``; ``ResultTimeout`` says whether any worker was serving the vehicle."""
        timeout = self.settings.result_timeout_s if timeout is None else timeout
        try:
            return self.results.wait_for(seq, timeout)
        except ResultTimeout as exc:
            served = "a worker was subscribed" if self.has_worker else "no worker serves this vehicle now"
            raise ResultTimeout(f"{exc} ({served})") from None

    def request(self, left: np.ndarray, right: np.ndarray, timeout: float | None = None,
                capture_time: float | None = None) -> StreamResult:
        """Send one pair and wait for its answer (any status: ok, no_estimate, skipped, stale, overloaded, refused or
        error)."""
        return self.result(self.send(left, right, capture_time), timeout)

    async def asend(self, left: np.ndarray, right: np.ndarray, capture_time: float | None = None) -> int:
        return await asyncio.to_thread(self.send, left, right, capture_time)

    async def arequest(self, left: np.ndarray, right: np.ndarray, timeout: float | None = None) -> StreamResult:
        """``request`` for asyncio code."""
        seq = await self.asend(left, right)
        return await asyncio.to_thread(self.result, seq, timeout)

    def close(self) -> None:
        self.publisher.close()
        self.results.close()
        self.close_session()
