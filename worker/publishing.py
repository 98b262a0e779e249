"""Answers going out: one result per frame on the vehicle's result keys in this worker's own key space (errors on
their own key), one publisher pair per vehicle, declared on its first answer. Used by the processing thread only."""
from __future__ import annotations

import logging
import time
from collections import Counter
from typing import Any

import numpy as np
import zenoh

from egomotion.protocol import DROP_STATUSES, EncodedDepth, FrameHeader, ResultHeader, encode_result, keys

from .inbox import Pending
from .load import AnswerWindow

log = logging.getLogger("egomotion.worker")


class ResultPublisher:
    """Publishes a worker's results for the vehicles it serves; counts skipped, dropped and error answers in
    ``stats`` and every answer in ``answers`` (the drop rate). ``legacy_drop_status``: drops are answered
    ``skipped`` (no ``late_ms``), which SDKs from before the drop statuses read."""

    def __init__(self, session: Any, worker_id: str, depth_encoding: str, stats: Counter[str],
                 answers: AnswerWindow | None = None, legacy_drop_status: bool = False) -> None:
        self.session = session
        self.worker_id = worker_id
        self.depth_encoding = depth_encoding
        self.stats = stats
        self.answers = answers or AnswerWindow()
        self.legacy_drop_status = legacy_drop_status
        self._publishers: dict[str, tuple[Any, Any]] = {}

    def _publishers_for(self, vehicle: str) -> tuple[Any, Any]:
        pair = self._publishers.get(vehicle)
        if pair is None:
            # BLOCK: a result is never dropped by a full queue (results are small; the vehicle paces frames).
            pair = tuple(self.session.declare_publisher(key(self.worker_id, vehicle),
                                                        congestion_control=zenoh.CongestionControl.BLOCK)
                         for key in (keys.motion_key, keys.errors_key))
            self._publishers[vehicle] = pair
        return pair

    def publish(self, vehicle: str, header: ResultHeader, mask: np.ndarray | None = None,
                depth: np.ndarray | EncodedDepth | None = None, valid_mask: np.ndarray | None = None) -> None:
        """Send one result (stamped ``published_time``): errors on the vehicle's errors key, the rest on motion."""
        self.answers.record(header.status)
        update: dict[str, Any] = {"published_time": time.time()}
        if self.legacy_drop_status and header.status in DROP_STATUSES:
            update.update(status="skipped", late_ms=None, reason=f"{header.status}: {header.reason}")
        header = header.model_copy(update=update)
        payload = encode_result(header, mask, depth, self.depth_encoding, valid_mask)
        motion_pub, errors_pub = self._publishers_for(vehicle)
        (errors_pub if header.status == "error" else motion_pub).put(payload)

    def skipped(self, vehicle: str, header: FrameHeader, item: Pending, reason: str) -> None:
        """Answer a frame that will not be estimated (``skipped``, with the reason)."""
        self.stats["skipped"] += 1
        self.publish(vehicle, ResultHeader(
            vehicle_id=vehicle, seq=header.seq, status="skipped", reason=reason, capture_time=header.capture_time,
            worker_id=self.worker_id, received_time=item.received))

    def dropped(self, vehicle: str, header: FrameHeader, item: Pending, status: str, reason: str,
                late_ms: float | None = None) -> None:
        """Answer a frame the overload policy dropped: ``status`` is one of ``DROP_STATUSES`` (``stale`` with
        ``late_ms``, how long it waited)."""
        self.stats[status] += 1
        self.publish(vehicle, ResultHeader(
            vehicle_id=vehicle, seq=header.seq, status=status, reason=reason, capture_time=header.capture_time,
            worker_id=self.worker_id, received_time=item.received,
            late_ms=None if late_ms is None else round(max(0.0, late_ms), 3)))

    def error(self, vehicle: str, header: FrameHeader | None, item: Pending, code: str, text: str) -> None:
        """Answer a rejected frame with the protocol error ``code`` and a text naming the problem (``header``: None
        when the frame's header could not be read)."""
        self.stats["error"] += 1
        log.warning("rejected frame %s: %s: %s", header.seq if header else "?", code, text,
                    extra={"worker_id": self.worker_id, "vehicle_id": vehicle})
        self.publish(vehicle, ResultHeader(
            vehicle_id=vehicle, seq=None if header is None else header.seq, status="error", error_code=code,
            reason=text, capture_time=None if header is None else header.capture_time, worker_id=self.worker_id,
            received_time=item.received))

    def forget(self, vehicle: str) -> None:
        """Undeclare the vehicle's publishers (it left this worker)."""
        for publisher in self._publishers.pop(vehicle, ()):
            publisher.undeclare()

    def entities(self) -> list[Any]:
        """Every publisher declared now (for the worker to undeclare when it stops)."""
        return [p for pair in self._publishers.values() for p in pair]
