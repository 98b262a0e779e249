"""Live vehicles: what the stream workers publish, followed on the zenoh session ``egomotion serve`` holds.

The monitor only listens to what protocol v1 already carries (``docs/protocol.md``): the vehicles' liveliness
tokens and every worker's result messages (``egomotion/v1/vehicles/*/motion``, decoded by the protocol's own
``decode_result``). Per vehicle it keeps the trail of ``accumulated_pose`` positions (top view, x and z), the
last inlier ratio and the worker's latency. Without a zenoh session (``python -m service``, ``serve
--no-stream``) the panel says so.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response

from egomotion.protocol import DROP_STATUSES, ProtocolError, decode_result, keys

from ..sessions import Session
from .auth import page_session
from .render import render

log = logging.getLogger(__name__)
router = APIRouter(prefix="/ui/live", include_in_schema=False)
TRAIL_POINTS = 2000  # per vehicle, the newest kept
STREAMING_S = 10.0  # a vehicle without a token counts as streaming this long after its last result
FORGET_S = 300.0


@dataclass
class VehicleView:
    """What the panel shows of one vehicle."""

    vehicle_id: str
    live: bool = False  # its liveliness token is up
    last_seen: float | None = None  # this server's clock, UNIX seconds
    results: int = 0
    seq: int | None = None
    status: str | None = None
    reason: str | None = None
    inlier_ratio: float | None = None
    latency_ms: float | None = None  # worker_total: from the frame's arrival at the worker to its result
    worker_id: str | None = None
    trail: deque = field(default_factory=lambda: deque(maxlen=TRAIL_POINTS))

    def as_json(self, now: float) -> dict[str, Any]:
        return {"vehicle_id": self.vehicle_id, "live": self.live, "results": self.results, "seq": self.seq,
                "status": self.status, "reason": self.reason, "inlier_ratio": self.inlier_ratio,
                "latency_ms": self.latency_ms, "worker_id": self.worker_id,
                "age_s": None if self.last_seen is None else round(now - self.last_seen, 3),
                "trail": [list(p) for p in self.trail]}


class VehicleMonitor:
    """Subscribes to the vehicles' tokens and results on a zenoh session; :meth:`snapshot` for the page."""

    def __init__(self, session: Any) -> None:
        self._session = session
        self._lock = threading.Lock()
        self._vehicles: dict[str, VehicleView] = {}
        self._declared: list[Any] = []

    def start(self) -> "VehicleMonitor":
        liveliness = self._session.liveliness()
        self._declared.append(liveliness.declare_subscriber(keys.VEHICLE_TOKENS, self._on_token, history=True))
        self._declared.append(self._session.declare_subscriber(keys.ALL_MOTION, self._on_result))
        return self

    def close(self) -> None:
        for entity in self._declared:
            try:
                entity.undeclare()
            except Exception:  # the session may be closed already
                pass
        self._declared.clear()

    def _view(self, vehicle: str) -> VehicleView:
        view = self._vehicles.get(vehicle)
        if view is None:
            view = self._vehicles[vehicle] = VehicleView(vehicle)
        return view

    def _on_token(self, sample: Any) -> None:
        import zenoh

        vehicle = keys.vehicle_of(str(sample.key_expr))
        if vehicle is not None:
            with self._lock:
                self._view(vehicle).live = sample.kind == zenoh.SampleKind.PUT

    def _on_result(self, sample: Any) -> None:
        try:
            header = decode_result(sample.payload.to_bytes()).header
        except ProtocolError as exc:  # not ours to answer: note it and go on
            log.debug("live panel: undecodable result on %s: %s", sample.key_expr, exc)
            return
        with self._lock:
            view = self._view(header.vehicle_id)
            view.last_seen, view.results = time.time(), view.results + 1
            view.seq, view.status, view.reason, view.worker_id = header.seq, header.status, header.reason, \
                header.worker_id
            if header.status == "skipped" or header.status in DROP_STATUSES:
                return  # a frame not estimated (skipped, or dropped by the overload policy): no latency to show
            view.latency_ms = header.timings_ms.get("worker_total")
            if header.inlier_ratio is not None:
                view.inlier_ratio = header.inlier_ratio
            if header.reset:
                view.trail.clear()  # a new origin: the old trail is in other coordinates
            if header.accumulated_pose is not None:
                pose = header.accumulated_pose
                view.trail.append((round(pose[0][3], 3), round(pose[2][3], 3)))

    def snapshot(self) -> list[dict[str, Any]]:
        """The vehicles streaming now (token up, or a result in the last ``STREAMING_S``), by id."""
        now = time.time()
        with self._lock:
            for vehicle in [v for v, view in self._vehicles.items()
                            if not view.live and (view.last_seen or 0) < now - FORGET_S]:
                del self._vehicles[vehicle]
            return [view.as_json(now) for _, view in sorted(self._vehicles.items())
                    if view.live or (view.last_seen is not None and now - view.last_seen <= STREAMING_S)]


def _monitor(request: Request) -> VehicleMonitor | None:
    return request.app.state.service.live


@router.get("")
def live_page(request: Request, session: Session = Depends(page_session)) -> Response:
    return render(request, "live.html", {"session": session, "active": "live",
                                         "live_available": _monitor(request) is not None})


@router.get("/vehicles")
def live_vehicles(request: Request, _session: Session = Depends(page_session)) -> JSONResponse:
    monitor = _monitor(request)
    return JSONResponse({"available": monitor is not None, "vehicles": [] if monitor is None else monitor.snapshot()},
                        headers={"Cache-Control": "no-store"})
