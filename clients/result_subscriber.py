"""Results of one vehicle or all, as the workers publish them: checked (the owner's only), then delivered to a callback,
the blocking ``get``/``wait_for`` and the ``stream()`` async iterators."""
from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import OrderedDict
from typing import Any, AsyncIterator, Callable, Iterator

from egomotion.protocol import ProtocolError, decode_result, keys
from egomotion.settings.streaming import StreamSettings

from .owners import WorkerView
from .stream_errors import ResultTimeout
from .stream_result import StreamResult
from .stream_session import SessionOwner, stream_settings

log = logging.getLogger("egomotion.clients.stream")


class ResultSubscriber(SessionOwner):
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
        settings = stream_settings(settings)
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
        topics = keys.RESULT_TOPICS if include_errors else ("motion",)
        self.subscriptions = [keys.vehicle_results(vehicle_id, topic) for topic in topics]
        self._subscribers = [self.session.declare_subscriber(key, self._on_sample) for key in self.subscriptions]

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
        worker, vehicle = keys.result_origin(result.key) or (None, None)
        if vehicle != result.vehicle_id:
            return f"it names vehicle {result.vehicle_id!r}, not the vehicle of its key"
        if worker != result.header.worker_id:
            return (f"it names worker {result.header.worker_id!r} but was published in the key space of worker "
                    f"{worker!r}")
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
        self.close_session()
