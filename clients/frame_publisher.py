"""The vehicle side of the stream: stereo pairs encoded and published on the vehicle's frame key."""
from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from egomotion.camera import Camera
from egomotion.concurrency import both
from egomotion.images import read_image, resize
from egomotion.protocol import encode_frame, keys
from egomotion.settings.streaming import StreamSettings

from .stream_errors import NoWorkerError, StreamError
from .stream_session import SessionOwner, stream_settings


class FramePublisher(SessionOwner):
    """The vehicle side: encodes stereo pairs (PNG by default) and publishes them on the vehicle's key.

    A liveliness token ``egomotion/v1/vehicles/{vehicle}`` announces the vehicle, which is how workers learn that
    it exists and decide which of them serves it. Sequence numbers start at 0 and increase by one per ``send``.
    """

    def __init__(self, vehicle_id: str, camera: Camera, settings: StreamSettings | None = None, session: Any = None,
                 encoding: str | None = None, send_size: tuple[int, int] | None = None) -> None:
        import zenoh

        from egomotion.estimator_options import parse_size

        settings = stream_settings(settings)
        self.vehicle_id = keys.check_id(vehicle_id)
        self.encoding = encoding or settings.image_encoding
        self.send_size = send_size or parse_size(settings.send_size)
        self.camera = camera
        self.sent_camera = camera if self.send_size is None else camera.scaled(*self.send_size)
        super().__init__(settings, session)
        self.key = keys.frames_key(self.vehicle_id)
        # BLOCK: a frame is never dropped by a full local queue; a slow worker skips frames instead (and says so).
        self._publisher = self.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.BLOCK)
        self._token = self.session.liveliness().declare_token(keys.vehicle_token_key(self.vehicle_id))
        self._seq = 0
        self._lock = threading.Lock()

    @property
    def has_worker(self) -> bool:
        """True while some worker subscribes to this vehicle's frames."""
        return bool(self._publisher.matching_status.matching)

    def wait_for_worker(self, timeout: float | None = None) -> None:
        """Block until a worker serves this vehicle; ``NoWorkerError`` after ``timeout`` (default: settings)."""
        timeout = self.settings.worker_wait_s if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while not self.has_worker:
            if time.monotonic() >= deadline:
                router = ", ".join(self.settings.zenoh_connect) or "zenoh"
                raise NoWorkerError(
                    f"no worker serves vehicle {self.vehicle_id!r} (no subscriber on {self.key}) after {timeout:g} s; "
                    f"is `egomotion worker` running and connected to {router}?")
            time.sleep(0.01)

    def next_seq(self) -> int:
        return self._seq

    def encode(self, left: np.ndarray, right: np.ndarray, capture_time: float | None = None,
               seq: int | None = None) -> tuple[int, bytes]:
        """Encode one pair (resizing first if ``send_size``); returns (seq, message)."""
        if self.send_size is not None:
            left, right = both(lambda image: resize(np.asarray(image), *self.send_size), left, right)
        with self._lock:
            if seq is None:
                seq = self._seq
            self._seq = seq + 1
        payload = encode_frame(self.vehicle_id, seq, left, right, camera=self.sent_camera,
                               capture_time=capture_time, encoding=self.encoding,
                               jpeg_quality=self.settings.jpeg_quality, sent_time=time.time())
        return seq, payload

    def publish(self, payload: bytes) -> None:
        if self._closed:
            raise StreamError("publisher is closed")
        self._publisher.put(payload)

    def send(self, left: np.ndarray, right: np.ndarray, capture_time: float | None = None,
             seq: int | None = None) -> int:
        """Encode and publish one stereo pair; returns its sequence number. Never waits for a worker."""
        seq, payload = self.encode(left, right, capture_time, seq)
        self.publish(payload)
        return seq

    def send_files(self, left_path: str | Path, right_path: str | Path, capture_time: float | None = None) -> int:
        """Read two image files (``egomotion.images.read_image``) and send them."""
        return self.send(read_image(left_path), read_image(right_path), capture_time)

    async def asend(self, left: np.ndarray, right: np.ndarray, capture_time: float | None = None) -> int:
        """``send`` without blocking the event loop (encoding runs in a thread)."""
        seq, payload = await asyncio.to_thread(self.encode, left, right, capture_time)
        await asyncio.to_thread(self.publish, payload)
        return seq

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for entity in (self._publisher, self._token):
            try:
                entity.undeclare()
            except Exception:
                pass
        self.close_session()
