"""Streaming SDK: publish stereo frames as a vehicle, receive the workers' results (protocol v1 over zenoh).

```python
from clients.stream import VehicleClient
with VehicleClient("car-7", camera, settings) as client:   # settings: egomotion.settings.streaming.StreamSettings
    client.wait_for_worker(timeout=10)
    result = client.request(left, right, timeout=5)          # send one pair, wait for its answer
    print(result.status, result.pose, result.latency_s)
```

- ``FramePublisher``: numpy arrays or image files in (``send``/``send_files``, ``asend`` for asyncio).
- ``ResultSubscriber``: results of one vehicle or all (``"*"``): a callback, ``get``/``wait_for`` with timeouts,
  ``async for result in subscriber.stream(timeout=...)``.
- ``VehicleClient``: both on one session, with end-to-end latency and ``request``/``arequest``.
- ``Trajectory``: absolute poses from results (holding the last pose across frames without a motion).
- ``list_workers(session)``: the status of every live worker (which vehicles each one serves).

A result is accepted only from the worker that owns its vehicle (rendezvous hashing over the live workers'
liveliness tokens, ``clients.owners``); others are counted in ``ResultSubscriber.rejected_results`` and dropped.

Errors: ``NoWorkerError`` (nobody serves the vehicle), ``ResultTimeout`` (no answer in time), ``FrameRejected``
(``result.raise_for_error()`` on an error result); all are ``StreamError``; the two timeouts are ``TimeoutError`` too.
"""
from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, AsyncIterator, Callable, Iterator

import numpy as np

from egomotion.camera import Camera
from egomotion.images import read_image, resize
from egomotion.protocol import ProtocolError, ResultMessage, decode_result, encode_frame, keys
from egomotion.concurrency import both
from egomotion.settings.streaming import StreamSettings

from .owners import WorkerView

log = logging.getLogger("egomotion.clients.stream")


class StreamError(RuntimeError):
    """Base of the streaming SDK's errors."""


class NoWorkerError(StreamError, TimeoutError):
    """No worker subscribed to the vehicle's frames within the timeout."""


class ResultTimeout(StreamError, TimeoutError):
    """No result arrived within the timeout."""


class FrameRejected(StreamError):
    """The worker answered a frame with an error result (``code`` is the protocol error code)."""

    def __init__(self, result: "StreamResult") -> None:
        super().__init__(f"vehicle {result.vehicle_id!r} frame {result.seq}: {result.header.error_code}: "
                         f"{result.header.reason}")
        self.result = result
        self.code = result.header.error_code


@dataclass
class StreamResult:
    """One result as the client received it: the decoded message plus client-side timing."""

    message: ResultMessage
    key: str
    received_time: float  # client clock, UNIX seconds
    latency_s: float | None = None  # end-to-end: handed to the SDK -> result received (same client only)

    @property
    def header(self):
        return self.message.header

    @property
    def vehicle_id(self) -> str:
        return self.message.header.vehicle_id

    @property
    def seq(self) -> int | None:
        return self.message.header.seq

    @property
    def status(self) -> str:
        return self.message.header.status

    @property
    def ok(self) -> bool:
        return self.message.ok

    @property
    def reason(self) -> str | None:
        return self.message.header.reason

    @property
    def reset(self) -> bool:
        return self.message.header.reset

    @property
    def pose(self) -> np.ndarray | None:
        return self.message.pose

    @property
    def accumulated_pose(self) -> np.ndarray | None:
        return self.message.accumulated_pose

    @property
    def refined_poses(self) -> list[tuple[int, int, np.ndarray]]:
        """``(prev_seq, seq, T(prev_seq -> seq))`` of earlier pairs as the worker's windowed refinement now has
        them, each replacing that pair's earlier pose (empty unless the worker refines: its ``window`` setting;
        :class:`Trajectory` applies them)."""
        return self.message.refined_poses

    @property
    def inlier_mask(self) -> np.ndarray | None:
        return self.message.inlier_mask

    @property
    def valid_mask(self) -> np.ndarray | None:
        """The pixels the geometry judged (None unless the worker sends them: ``send_valid_mask``)."""
        return self.message.valid_mask

    @property
    def depth(self) -> np.ndarray | None:
        return self.message.depth

    def raise_for_error(self) -> "StreamResult":
        """Raise ``FrameRejected`` if this is an error result; return self otherwise."""
        if self.status == "error":
            raise FrameRejected(self)
        return self


def _settings(settings: StreamSettings | None) -> StreamSettings:
    return settings if settings is not None else StreamSettings()


class _SessionOwner:
    """Opens a session from settings unless one is given; closes only what it opened."""

    def __init__(self, settings: StreamSettings, session: Any) -> None:
        from egomotion.transport import open_session

        self.settings = settings
        self._own_session = session is None
        self.session = open_session(settings) if session is None else session
        self._closed = False

    def _close_session(self) -> None:
        if self._own_session and not self.session.is_closed():
            self.session.close()


class FramePublisher(_SessionOwner):
    """The vehicle side: encodes stereo pairs (PNG by default) and publishes them on the vehicle's key.

    A liveliness token ``egomotion/v1/vehicles/{vehicle}`` announces the vehicle, which is how workers learn that
    it exists and decide which of them serves it. Sequence numbers start at 0 and increase by one per ``send``.
    """

    def __init__(self, vehicle_id: str, camera: Camera, settings: StreamSettings | None = None, session: Any = None,
                 encoding: str | None = None, send_size: tuple[int, int] | None = None) -> None:
        import zenoh

        from egomotion.estimator_options import parse_size

        settings = _settings(settings)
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
                raise NoWorkerError(
                    f"no worker serves vehicle {self.vehicle_id!r} (no subscriber on {self.key}) after {timeout:g} s; "
                    f"is `egomotion worker` running and connected to {', '.join(self.settings.zenoh_connect) or 'zenoh'}?")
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
        self._close_session()

    def __enter__(self) -> "FramePublisher":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ResultSubscriber(_SessionOwner):
    """Results of one vehicle (or ``"*"`` for all): on ``.../motion`` and ``.../errors``.

    Deliveries go to ``callback`` (called on a zenoh thread: keep it short), to the blocking ``get``/``wait_for``,
    and to every running ``stream()`` async iterator. Up to ``buffer`` results are kept for ``get``/``wait_for``.

    With ``verify_owner`` (default) a result is delivered only when it was published on its own vehicle's key by
    the worker that owns the vehicle (``clients.owners.WorkerView``); any other is dropped and counted in
    ``rejected_results``. ``owner_grace_s``: how long a worker that handed a vehicle over is still heard.
    """

    def __init__(self, vehicle_id: str = "*", settings: StreamSettings | None = None, session: Any = None,
                 callback: Callable[[StreamResult], None] | None = None, include_errors: bool = True,
                 buffer: int = 10_000, verify_owner: bool = True, owner_grace_s: float = 2.0) -> None:
        settings = _settings(settings)
        super().__init__(settings, session)
        self.vehicle_id = vehicle_id
        self.callback = callback
        self.invalid_messages = 0
        self.rejected_results = 0
        self.workers = WorkerView(self.session, owner_grace_s) if verify_owner else None
        self._buffer: OrderedDict[int, StreamResult] = OrderedDict()  # arrival order
        self._max_buffer = buffer
        self._cond = threading.Condition()
        self._counter = 0
        self._async_sinks: list[tuple[asyncio.AbstractEventLoop, asyncio.Queue]] = []
        self.on_result: list[Callable[[StreamResult], None]] = []  # internal hooks (latency)
        chunk = "*" if vehicle_id == "*" else keys.check_id(vehicle_id)
        topics = ["motion", "errors"] if include_errors else ["motion"]
        self._subscribers = [self.session.declare_subscriber(f"{keys.PREFIX}/vehicles/{chunk}/{topic}", self._on_sample)
                             for topic in topics]

    def _on_sample(self, sample: Any) -> None:
        received = time.time()
        try:
            message = decode_result(sample.payload.to_bytes())
        except ProtocolError as exc:
            self.invalid_messages += 1
            log.warning("ignored an invalid result message on %s: %s", sample.key_expr, exc)
            return
        result = StreamResult(message, str(sample.key_expr), received)
        problem = self._untrusted(result)
        if problem is not None:
            self.rejected_results += 1
            log.warning("ignored a result on %s: %s", result.key, problem)
            return
        for hook in self.on_result:
            hook(result)
        if self.callback is not None:
            try:
                self.callback(result)
            except Exception:
                log.exception("result callback failed")
        with self._cond:
            self._counter += 1
            self._buffer[self._counter] = result
            while len(self._buffer) > self._max_buffer:
                self._buffer.popitem(last=False)
            self._cond.notify_all()
            sinks = list(self._async_sinks)
        for loop, sink in sinks:
            try:
                loop.call_soon_threadsafe(sink.put_nowait, result)
            except RuntimeError:  # that loop is closed
                pass

    def _untrusted(self, result: StreamResult) -> str | None:
        """Why ``result`` is not to be believed, or None."""
        vehicle = keys.vehicle_of(result.key)
        if vehicle != result.vehicle_id:
            return f"it names vehicle {result.vehicle_id!r}, not the vehicle of its key"
        if self.workers is not None and not self.workers.may_answer(vehicle, result.header.worker_id):
            return (f"worker {result.header.worker_id!r} does not own vehicle {vehicle!r} (owner: "
                    f"{self.workers.owner(vehicle) or 'no live worker'})")
        return None

    def _wait(self, match: Callable[[StreamResult], bool], timeout: float, what: str) -> StreamResult:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for key, result in self._buffer.items():
                    if match(result):
                        del self._buffer[key]
                        return result
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ResultTimeout(f"no result {what} within {timeout:g} s")
                self._cond.wait(remaining)

    def get(self, timeout: float | None = None) -> StreamResult:
        """The oldest unread result; ``ResultTimeout`` if none arrives within ``timeout``."""
        timeout = self.settings.result_timeout_s if timeout is None else timeout
        return self._wait(lambda r: True, timeout, f"for vehicle {self.vehicle_id!r}")

    def wait_for(self, seq: int, timeout: float | None = None, vehicle_id: str | None = None) -> StreamResult:
        """The result of frame ``seq`` (of ``vehicle_id`` when subscribed to all vehicles)."""
        timeout = self.settings.result_timeout_s if timeout is None else timeout
        vehicle = vehicle_id or self.vehicle_id
        return self._wait(lambda r: r.seq == seq and (vehicle == "*" or r.vehicle_id == vehicle), timeout,
                          f"for frame seq {seq} of vehicle {vehicle!r}")

    def drain(self) -> list[StreamResult]:
        """Every buffered result, oldest first (non-blocking)."""
        with self._cond:
            results = list(self._buffer.values())
            self._buffer.clear()
        return results

    def iter(self, timeout: float | None = None) -> Iterator[StreamResult]:
        """Blocking iterator; raises ``ResultTimeout`` when no result comes within ``timeout``."""
        while True:
            yield self.get(timeout)

    async def stream(self, timeout: float | None = None) -> AsyncIterator[StreamResult]:
        """``async for result in subscriber.stream(timeout=5)``: every result from now on, in arrival order.

        Raises ``ResultTimeout`` when none arrives within ``timeout`` seconds (``None``: wait forever).
        """
        sink: asyncio.Queue = asyncio.Queue()
        entry = (asyncio.get_running_loop(), sink)
        with self._cond:
            self._async_sinks.append(entry)
        try:
            while True:
                try:
                    yield await asyncio.wait_for(sink.get(), timeout)
                except asyncio.TimeoutError:
                    raise ResultTimeout(f"no result for vehicle {self.vehicle_id!r} within {timeout:g} s") from None
        finally:
            with self._cond:
                self._async_sinks.remove(entry)

    def __aiter__(self) -> AsyncIterator[StreamResult]:
        return self.stream(self.settings.result_timeout_s)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for subscriber in self._subscribers:
            try:
                subscriber.undeclare()
            except Exception:
                pass
        if self.workers is not None:
            self.workers.close()
        self._close_session()

    def __enter__(self) -> "ResultSubscriber":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class VehicleClient:
    """A vehicle's whole conversation on one zenoh session: publish frames, receive their results, measure latency."""

    def __init__(self, vehicle_id: str, camera: Camera, settings: StreamSettings | None = None, session: Any = None,
                 callback: Callable[[StreamResult], None] | None = None, **publisher_options: Any) -> None:
        from egomotion.transport import open_session

        self.settings = _settings(settings)
        self._own_session = session is None
        self.session = open_session(self.settings) if session is None else session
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
        """Send one pair and wait for its answer (any status: ok, no_estimate, skipped or error)."""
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
        if self._own_session and not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> "VehicleClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def list_workers(session: Any, timeout: float = 2.0) -> list[dict]:
    """The status of every live worker (``egomotion/v1/workers/*/status``), sorted by worker id.

    Each entry has ``worker_id``, ``live_workers``, ``owned_vehicles``, ``stats``, ``frontend``, ``model_id``, ...
    """
    import json

    statuses = []
    for reply in session.get(keys.ALL_WORKER_STATUS, timeout=timeout):
        if reply.ok is not None:
            try:
                statuses.append(json.loads(reply.ok.payload.to_bytes()))
            except ValueError:
                log.warning("ignored an invalid worker status on %s", reply.ok.key_expr)
    return sorted(statuses, key=lambda s: s.get("worker_id", ""))


@dataclass
class Trajectory:
    """Absolute poses (frame 0's camera = identity) from streamed results.

    A result with a motion chains ``pose[prev_seq] @ T(prev_seq -> seq)`` (the same product as
    ``egomotion.poses.accumulate``); a frame without one (reset, skipped, error, never answered) holds the
    last known pose, as ``egomotion run`` does with an identity for a frame pair without an estimate. A pair that a
    later result's ``refined_poses`` refined (a worker with the windowed refinement on) uses its latest refined pose
    instead of its answer's, as ``egomotion run``'s trajectory uses the refined poses.
    """

    results: dict[int, StreamResult] = field(default_factory=dict)
    # (prev_seq, seq) -> (seq of the result that carried it, pose): the latest refinement of each pair
    refined: dict[tuple[int, int], tuple[int, np.ndarray]] = field(default_factory=dict)

    def add(self, result: StreamResult) -> None:
        if result.seq is not None and result.seq not in self.results:  # the first answer wins
            self.results[result.seq] = result
            for prev_seq, seq, pose in result.refined_poses:  # a later answer's refinement supersedes, in any order
                if (prev_seq, seq) not in self.refined or self.refined[(prev_seq, seq)][0] < result.seq:
                    self.refined[(prev_seq, seq)] = (result.seq, pose)

    def poses(self, count: int) -> np.ndarray:
        """``count`` poses, for seqs ``0 .. count-1``."""
        absolute: list[np.ndarray] = []
        for seq in range(count):
            result = self.results.get(seq)
            previous = absolute[-1] if absolute else np.eye(4)
            if seq == 0:
                absolute.append(np.eye(4))
            elif result is not None and result.pose is not None and result.header.prev_seq is not None \
                    and result.header.prev_seq < seq:
                pose = self.refined.get((result.header.prev_seq, seq), (seq, result.pose))[1]
                absolute.append(absolute[result.header.prev_seq] @ pose)
            else:
                absolute.append(previous)
        return np.stack(absolute)
