"""The zenoh inference worker: frames of the vehicles it owns in, results out.

Threads (zenoh callbacks never wait on the estimator):
- zenoh callbacks only copy the payload into the vehicle's inbox and schedule the vehicle;
- the *processing* thread takes vehicles round-robin, skips or queues per policy, decodes, runs the Estimator
  and publishes results (it alone touches per-vehicle state, the Estimator and the publishers);
- the *control* thread follows liveliness changes, recomputes which vehicles this worker owns (rendezvous
  hashing, ``worker.sharding``) and declares / undeclares the per-vehicle frame subscribers;
- the *watchdog* thread follows the processing thread's heartbeat and withdraws the worker's token when it stalls.
"""
from __future__ import annotations

import heapq
import json
import logging
import os
import queue
import re
import secrets
import socket
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import zenoh

from egomotion.camera import Camera
from egomotion.concurrency import concurrently
from egomotion.estimator import Estimator, Measurement
from egomotion.estimator_options import EstimatorOptions
from egomotion.images import ImageError
from egomotion.protocol import (
    FrameHeader,
    FrameLimits,
    ProtocolError,
    RefinedPose,
    ResultHeader,
    decode_frame,
    EncodedDepth,
    decode_frame_header,
    encode_depth_blob,
    encode_result,
    keys,
    pose_list,
)
from egomotion.protocol.envelope import header_prefix
from egomotion.settings.streaming import WorkerSettings

from .reorder import Arrival, Reorder, fingerprint
from .sharding import Membership, owner
from .state import VehicleState

log = logging.getLogger("egomotion.worker")
# Headers (~1 KB each, 64 KiB at most) of frames to report as skipped / oversized that one vehicle's inbox keeps.
MAX_REPORTS = 1024


def default_worker_id() -> str:
    """``host-pid-xxxx``, restricted to the characters a key-expression chunk allows."""
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname()) or "worker"
    return f"{host[:40]}-{os.getpid()}-{secrets.token_hex(2)}".lstrip("-._") or f"worker-{secrets.token_hex(4)}"


def estimator_from_settings(settings: WorkerSettings) -> Estimator:
    """The Estimator the worker settings describe (``EstimatorOptions``: the one recipe of every face)."""
    return EstimatorOptions.from_fields(settings).build()


@dataclass
class Pending:
    """A received frame waiting for the processing thread."""

    payload: bytes  # the whole message, or only its header prefix when it will not be processed
    received: float  # worker clock, UNIX seconds
    oversize: int | None = None  # the real size of a message over the limit
    overflow: bool = False  # pushed out of a full inbox: to be reported as skipped


class Worker:
    """One inference worker. ``start()`` joins zenoh and serves; ``stop()`` leaves (its vehicles move on)."""

    def __init__(self, settings: WorkerSettings, estimator: Estimator | None = None, session: Any = None) -> None:
        self.settings = settings
        self.worker_id = settings.worker_id or default_worker_id()
        self.estimator = estimator
        self.device: str | None = None  # settings.device resolved (auto -> cpu / cuda) by start()
        self.limits = FrameLimits(max_bytes=settings.max_frame_bytes, max_pixels=settings.max_image_pixels)
        self.membership = Membership(self.worker_id)
        self.stats: Counter[str] = Counter()
        self.started_at = time.time()
        self._session = session
        self._own_session = session is None
        self._lock = threading.Lock()
        self._inbox: dict[str, deque[Pending]] = {}
        self._scheduled: set[str] = set()
        self._acquired: dict[str, str] = {}  # vehicle -> why this worker owns it (control -> processing)
        self._work: queue.Queue[tuple] = queue.Queue()
        self._states: dict[str, VehicleState] = {}  # processing thread only
        self._publishers: dict[str, tuple[Any, Any]] = {}  # processing thread only
        self._timers: list[tuple[float, str]] = []  # (when, vehicle): held frames to serve anyway; processing only
        self._subscribers: dict[str, Any] = {}  # control thread only
        self._owned: set[str] = set()
        self._refused: set[str] = set()  # owned by hashing, beyond max_vehicles (control thread writes, with _owned)
        self._changed = threading.Event()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._declared: list[Any] = []
        self._ready = threading.Event()
        self._beat = time.monotonic()  # the processing loop's heartbeat: set each time it comes round
        self._stalled_at: float | None = None  # when the watchdog found the loop silent (monotonic)
        self.foxglove: Any = None  # the live Foxglove server (settings.foxglove), started by start()

    # ------------------------------------------------------------------------------------------ lifecycle

    def start(self) -> "Worker":
        """Build the Estimator (if not given), join zenoh, announce the worker, start serving."""
        from egomotion.transport import open_session

        if self.estimator is None:
            self.estimator = estimator_from_settings(self.settings)
        self.device = EstimatorOptions.from_fields(self.settings).resolved_device()
        if self._session is None:
            self._session = open_session(self.settings)
        session = self._session
        liveliness = session.liveliness()
        self._declared.append(liveliness.declare_subscriber(keys.WORKER_TOKENS, self._on_worker_token, history=True))
        self._declared.append(liveliness.declare_subscriber(keys.VEHICLE_TOKENS, self._on_vehicle_token, history=True))
        # The current members, synchronously, so that the first assignment already sees the other workers.
        for key_expr, kind in ((keys.WORKER_TOKENS, "worker"), (keys.VEHICLE_TOKENS, "vehicle")):
            for reply in liveliness.get(key_expr, timeout=2.0):
                if reply.ok is not None:
                    self._member(kind, str(reply.ok.key_expr), alive=True)
        self._declared.append(session.declare_queryable(keys.worker_status_key(self.worker_id), self._on_status_query))
        if self.settings.foxglove is not None and self.foxglove is None:
            self._start_foxglove()
        self._token = liveliness.declare_token(keys.worker_token_key(self.worker_id))
        self._beat = time.monotonic()
        for name, target in (("processing", self._processing_loop), ("control", self._control_loop),
                             ("watchdog", self._watchdog_loop)):
            thread = threading.Thread(target=target, name=f"egomotion-worker-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        self._changed.set()
        self._ready.wait(5.0)
        log.info("worker serving via %s (frontend %s, model %s, size %s, device %s, policy %s)",
                 ", ".join(self.settings.zenoh_connect) or self.settings.zenoh_mode, self.estimator.frontend.name,
                 self.estimator.frontend.model_id, self.settings.size, self.device,
                 self.settings.behind_policy,
                 extra={"worker_id": self.worker_id})
        return self

    def _start_foxglove(self) -> None:
        """The live Foxglove server of ``settings.foxglove``; where it cannot start (its port taken), the worker
        leaves zenoh again and the error is raised: a worker never runs without the viewer it was asked for."""
        from egomotion.foxglove.live import LiveServer

        try:
            self.foxglove = LiveServer(self.settings.foxglove, name=f"egomotion worker {self.worker_id}")
        except OSError:
            self.stop()
            raise
        log.info("Foxglove live server on ws://%s", self.foxglove.address, extra={"worker_id": self.worker_id})

    def stop(self) -> None:
        """Stop serving and leave zenoh (idempotent). The token disappears, so the vehicles move to survivors."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._changed.set()
        for thread in self._threads:
            thread.join(timeout=1.0 if self.stalled else 10.0)  # a wedged loop never joins: do not wait for it
        token = getattr(self, "_token", None)
        for entity in [*self._subscribers.values(), *self._declared, *(p for pair in self._publishers.values()
                                                                     for p in pair), token]:
            try:
                if entity is not None:
                    entity.undeclare()
            except Exception:  # already gone with the session
                pass
        if self._own_session and self._session is not None:
            self._session.close()
        if self.foxglove is not None:
            self.foxglove.stop()
        log.info("worker stopped", extra={"worker_id": self.worker_id})

    def __enter__(self) -> "Worker":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def stalled(self) -> bool:
        """True once the processing loop stayed silent for ``heartbeat_timeout_s`` (the token is withdrawn)."""
        return self._stalled_at is not None

    def heartbeat_age_s(self) -> float:
        """Seconds since the processing loop last came round."""
        return time.monotonic() - self._beat

    def _watchdog_loop(self) -> None:
        """Liveness follows the processing loop: when it stops coming round, withdraw the liveliness token (the
        vehicles move to the other workers) and report unhealthy; a stall is final (``run_worker`` exits)."""
        timeout = self.settings.heartbeat_timeout_s
        while not self._stop.wait(min(0.25, timeout / 4)):
            age = self.heartbeat_age_s()
            if age <= timeout or self.stalled:
                continue
            self._stalled_at = time.monotonic()
            log.error("processing loop silent for %.1f s (heartbeat_timeout_s %.1f): withdrawing the worker token",
                      age, timeout, extra={"worker_id": self.worker_id})
            try:
                self._token.undeclare()
            except Exception:  # the session is closing anyway
                log.debug("token undeclare failed", exc_info=True)

    def status(self) -> dict:
        """JSON-able status (also served on ``egomotion/v1/workers/{id}/status``)."""
        _, workers, vehicles = self.membership.snapshot()
        with self._lock:
            pending = sum(len(box) for box in self._inbox.values())
            owned = sorted(self._owned)
            refused = sorted(self._refused)
        return {
            "worker_id": self.worker_id, "protocol": 1, "uptime_s": round(time.time() - self.started_at, 3),
            "live_workers": sorted(workers), "live_vehicles": sorted(vehicles), "owned_vehicles": owned,
            "refused_vehicles": refused, "max_vehicles": self.settings.max_vehicles,
            "pending_frames": pending, "stats": dict(self.stats),
            "healthy": not self.stalled, "heartbeat_age_s": round(self.heartbeat_age_s(), 3),
            "heartbeat_timeout_s": self.settings.heartbeat_timeout_s,
            "frontend": self.estimator.frontend.name if self.estimator else None,
            "model_id": self.estimator.frontend.model_id if self.estimator else None,
            "size": self.settings.size, "device": self.device, "behind_policy": self.settings.behind_policy,
        }

    # ----------------------------------------------------------------------------------- zenoh callbacks

    def _member(self, kind: str, key: str, alive: bool) -> None:
        member = keys.worker_of(key) if kind == "worker" else keys.vehicle_of(key)
        if member is not None and self.membership.update(kind, member, alive):
            self._changed.set()

    def _on_worker_token(self, sample: Any) -> None:
        self._member("worker", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _on_vehicle_token(self, sample: Any) -> None:
        self._member("vehicle", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _on_status_query(self, query: Any) -> None:
        try:
            query.reply(keys.worker_status_key(self.worker_id), json.dumps(self.status()).encode())
        except Exception:  # a vanished querier must not disturb serving
            log.debug("status reply failed", exc_info=True)

    def _on_frame(self, vehicle: str, sample: Any) -> None:
        """Runs on a zenoh thread: copy, enqueue, schedule; never decode or estimate here."""
        size = len(sample.payload)
        data = sample.payload.to_bytes()
        item = Pending(data, time.time())
        if size > self.limits.max_bytes:
            item = Pending(header_prefix(data), item.received, oversize=size)
        with self._lock:
            box = self._inbox.setdefault(vehicle, deque())
            box.append(item)
            waiting = [p for p in box if not p.overflow and p.oversize is None]
            if len(waiting) > self.settings.max_queue:  # memory bound: keep only the oldest one's header
                oldest = waiting[0]
                oldest.payload, oldest.overflow = header_prefix(oldest.payload), True
            if len(box) > self.settings.max_queue + MAX_REPORTS:  # a bound on the headers kept to report too:
                flagged = next(p for p in box if p.overflow or p.oversize is not None)  # a stalled loop must
                box.remove(flagged)  # not grow it without end
                self.stats["dropped_unreported"] += 1
            if vehicle not in self._scheduled:
                self._scheduled.add(vehicle)
                self._work.put(("frames", vehicle))

    # ----------------------------------------------------------------------------------------- control

    def _control_loop(self) -> None:
        seen_version = -1
        previous_workers: frozenset[str] | None = None
        previous_vehicles: frozenset[str] = frozenset()
        while not self._stop.is_set():
            self._changed.wait(0.5)
            self._changed.clear()
            if self._stop.is_set():
                break
            version, workers, vehicles = self.membership.snapshot()
            if version == seen_version:
                self._ready.set()
                continue
            seen_version = version
            owned, refused = self._within_capacity({v for v in vehicles if owner(v, workers) == self.worker_id})
            for vehicle in sorted(owned - self._owned):
                if previous_workers is None:
                    reason = "reassigned: this worker started while the vehicle was streaming"
                elif vehicle not in previous_vehicles:
                    reason = "appeared"
                else:
                    before = owner(vehicle, previous_workers)
                    reason = (f"reassigned: worker {before} left" if before not in workers
                              else f"reassigned from worker {before} (a worker joined or left)")
                self._acquire(vehicle, reason)
            for vehicle in sorted(self._owned - owned):
                new_owner = owner(vehicle, workers) if vehicle in vehicles else None
                self._release(vehicle, f"vehicle moved to worker {new_owner}" if new_owner else "vehicle left")
            with self._lock:  # together: the status never shows a refused vehicle freed but not yet served
                self._owned, self._refused = owned, refused
            previous_workers, previous_vehicles = workers, vehicles
            self._ready.set()

    def _within_capacity(self, mine: set[str]) -> tuple[set[str], set[str]]:
        """(served, refused): at most ``max_vehicles`` of the vehicles this worker owns, those it serves already
        first (a new vehicle never displaces one being served), then by id. A newly refused one is logged once."""
        limit = self.settings.max_vehicles
        kept = sorted(mine & self._owned)[:limit]
        kept += sorted(mine - self._owned)[:limit - len(kept)]
        refused = mine - set(kept)
        for vehicle in sorted(refused - self._refused):
            self.stats["vehicles_refused"] += 1
            log.warning("not serving vehicle: this worker serves %d vehicles already (max_vehicles)", limit,
                        extra={"worker_id": self.worker_id, "vehicle_id": vehicle})
        return set(kept), refused

    def _acquire(self, vehicle: str, reason: str) -> None:
        with self._lock:
            self._acquired[vehicle] = reason
        self._subscribers[vehicle] = self._session.declare_subscriber(
            keys.frames_key(vehicle), lambda sample, v=vehicle: self._on_frame(v, sample))
        log.info("serving vehicle (%s)", reason, extra={"worker_id": self.worker_id, "vehicle_id": vehicle})

    def _release(self, vehicle: str, reason: str) -> None:
        subscriber = self._subscribers.pop(vehicle, None)
        if subscriber is not None:
            subscriber.undeclare()
        self._work.put(("release", vehicle, reason, time.time()))
        log.info("released vehicle (%s)", reason, extra={"worker_id": self.worker_id, "vehicle_id": vehicle})

    # -------------------------------------------------------------------------------------- processing

    def _processing_loop(self) -> None:
        while not self._stop.is_set():
            self._beat = time.monotonic()
            wait = 0.2 if not self._timers else min(0.2, max(0.0, self._timers[0][0] - time.time()))
            try:
                item = self._work.get(timeout=wait)
            except queue.Empty:
                item = None
            self._serve_due()
            if item is not None:
                self._guarded(item[1], self._handle_release if item[0] == "release" else self._turn, *item[1:])

    def _guarded(self, vehicle: str, action: Callable[..., None], *args: Any) -> None:
        """Run one piece of serving; a failure is logged and counted, and serving goes on for every other vehicle."""
        try:
            action(*args)
        except Exception:
            self.stats["internal_errors"] += 1
            log.exception("unexpected failure while serving", extra={"worker_id": self.worker_id,
                                                                     "vehicle_id": vehicle})

    def _turn(self, vehicle: str) -> None:
        """A vehicle's turn: its pending frames, then (while nothing waits) the preparation of its next step."""
        self._handle_vehicle(vehicle)
        if self.settings.prepare_ahead and self._work.empty():
            self._prepare_ahead(vehicle)

    def _take(self, vehicle: str) -> list[Pending]:
        """The vehicle's pending frames for this turn (all for "newest", one for "queue")."""
        with self._lock:
            box = self._inbox.get(vehicle, deque())
            if self.settings.behind_policy == "queue":
                taken = []
                while box:  # flagged frames are reported at once, then one frame is processed
                    taken.append(box.popleft())
                    if not taken[-1].overflow and taken[-1].oversize is None:
                        break
            else:
                taken = list(box)
                box.clear()
            if box:
                self._work.put(("frames", vehicle))
            else:
                self._scheduled.discard(vehicle)
                self._inbox.pop(vehicle, None)
        return taken

    def _handle_vehicle(self, vehicle: str) -> None:
        state = self._state(vehicle)
        for item in self._take(vehicle):
            try:
                header = decode_frame_header(item.payload)
                if header.vehicle_id != vehicle:
                    raise ProtocolError("malformed", f"header vehicle_id {header.vehicle_id!r} differs from the "
                                                     f"key's vehicle {vehicle!r}")
            except ProtocolError as exc:
                code = "oversized" if item.oversize is not None else exc.code
                text = (f"frame is {item.oversize} bytes, the limit is {self.limits.max_bytes}"
                        if item.oversize is not None else exc.detail)
                self._publish_error(vehicle, None, item, code, text)
                continue
            verdict = state.order.offer(Arrival(header.seq, item.received, (item, header)),
                                        fingerprint(header_prefix(item.payload)), header.capture_time)
            if verdict == "duplicate":  # the first copy is (or will be) answered: one answer per frame
                self.stats["duplicates"] += 1
                log.info("dropped a duplicate of frame %d", header.seq,
                         extra={"worker_id": self.worker_id, "vehicle_id": vehicle})
            elif verdict == "late":
                self.stats["late"] += 1
                self._publish_skipped(vehicle, header, item, f"late: arrived after seq {state.order.next_seq - 1} "
                                                             f"was served (frames are never paired backwards)")
        self._serve_in_order(vehicle, state)

    def _serve_due(self) -> None:
        """Serve the held frames whose wait for a missing frame is over."""
        now = time.time()
        while self._timers and self._timers[0][0] <= now:
            _, vehicle = heapq.heappop(self._timers)
            state = self._states.get(vehicle)
            if state is not None:
                self._guarded(vehicle, self._serve_in_order, vehicle, state)

    def _serve_in_order(self, vehicle: str, state: VehicleState) -> None:
        """The frames the reorder buffer releases, in sequence order: report the flagged ones, skip all but the
        newest ("newest" policy) or process each ("queue")."""
        released, deadline = state.order.release(time.time())
        if deadline is not None:
            heapq.heappush(self._timers, (deadline, vehicle))
        entries: list[tuple[Pending, FrameHeader]] = [arrival.item for arrival in released]
        candidates = [i for i, (item, _) in enumerate(entries) if item.oversize is None and not item.overflow]
        chosen = set(candidates) if self.settings.behind_policy == "queue" else set(candidates[-1:])
        newest = entries[candidates[-1]][1].seq if candidates else None
        for i, (item, header) in enumerate(entries):
            state.observe(header.seq)
            if item.oversize is not None:
                self._publish_error(vehicle, header, item, "oversized",
                                    f"frame is {item.oversize} bytes, the limit is {self.limits.max_bytes}")
            elif item.overflow:
                self._publish_skipped(vehicle, header, item, f"worker behind: more than {self.settings.max_queue} "
                                                             "frames pending for this vehicle")
            elif i not in chosen:
                self._publish_skipped(vehicle, header, item, f"worker behind: superseded by newer frame seq {newest}")
            else:
                self._process(vehicle, header, item, state)

    def _prepare_ahead(self, vehicle: str) -> None:
        """While nothing waits: the per-frame work of the vehicle's next step (resize, SGBM disparity) on the
        frame it will start from, so the next frame's latency lacks it. Work the next step needs anyway,
        done only when no other frame is waiting; a failure here only means the step does it itself."""
        state = self._states.get(vehicle)
        previous = state.previous if state is not None else None
        if previous is None or previous.prepared is not None:
            return
        try:
            previous.prepared = self.estimator.prepare(previous.left, previous.right, previous.camera)
        except Exception as exc:  # the step reports the problem with the frame itself
            log.debug("prepare ahead failed: %s", exc, extra={"worker_id": self.worker_id, "vehicle_id": vehicle})

    def _state(self, vehicle: str) -> VehicleState:
        state = self._states.get(vehicle)
        if state is None:
            with self._lock:
                acquired = self._acquired.get(vehicle, "appeared")
            order = Reorder(self.settings.reorder_window, self.settings.reorder_wait_ms / 1e3)
            state = self._states[vehicle] = VehicleState(vehicle, acquired=acquired, order=order)
        return state

    def _handle_release(self, vehicle: str, reason: str, at: float) -> None:
        with self._lock:
            box = self._inbox.get(vehicle, deque())
            dropped = [p for p in box if p.received <= at]
            kept = deque(p for p in box if p.received > at)
            if kept:
                self._inbox[vehicle] = kept
            else:
                self._inbox.pop(vehicle, None)
        for item in dropped:  # frames this worker received but will not serve: say so
            try:
                header = decode_frame_header(item.payload)
            except ProtocolError:
                continue
            self._publish_skipped(vehicle, header, item, reason)
        state = self._states.pop(vehicle, None)
        for arrival in state.order.drain() if state is not None else ():  # held for a missing frame
            item, header = arrival.item
            self._publish_skipped(vehicle, header, item, reason)
        for publisher in self._publishers.pop(vehicle, ()):
            publisher.undeclare()

    def _resolve_camera(self, header: FrameHeader, state: VehicleState) -> Camera:
        if header.camera is not None:
            camera = header.camera.to_camera()
            if header.camera_ref is not None:
                state.camera_refs[header.camera_ref] = camera
            return camera
        camera = state.camera_refs.get(header.camera_ref or "")
        if camera is None:
            raise ProtocolError("unknown_calibration", f"camera_ref {header.camera_ref!r} was never sent inline to "
                                                       f"worker {self.worker_id}; send the calibration inline")
        return camera

    def _process(self, vehicle: str, header: FrameHeader, item: Pending, state: VehicleState) -> None:
        started = time.time()
        timings = {"queue": (started - item.received) * 1e3}
        t0 = time.perf_counter()
        try:
            frame = decode_frame(item.payload, self.limits)
            camera = self._resolve_camera(frame.header, state)
            if (frame.left.shape[1], frame.left.shape[0]) != camera.size:
                raise ProtocolError("wrong_shape", f"images are {frame.left.shape[1]}x{frame.left.shape[0]}, the "
                                                   f"calibration '{header.camera_ref}' is {camera.width}x{camera.height}")
        except ProtocolError as exc:
            self._publish_error(vehicle, header, item, exc.code, exc.detail)
            return
        item.payload = b""  # decoded: free the bytes early
        timings["decode"] = (time.perf_counter() - t0) * 1e3
        reason = state.reset_reason(header.seq, camera)
        base = dict(vehicle_id=vehicle, seq=header.seq, capture_time=header.capture_time,
                    worker_id=self.worker_id, received_time=item.received,
                    frontend=self.estimator.frontend.name, model_id=self.estimator.frontend.model_id)
        if reason is not None:
            state.start_chain(header.seq, frame.left, frame.right, camera)
            self.stats["reset"] += 1
            result = ResultHeader(status="no_estimate", reason=f"no previous frame to pair with ({reason})",
                                  reset=True, reset_reason=reason, accumulated_pose=pose_list(state.accumulated),
                                  origin_seq=state.origin_seq, timings_ms=self._finish(timings, started),
                                  refined_poses=self._refined_poses(state), **base)
            self._publish(vehicle, result)
            return
        previous = state.previous
        try:
            measurement = self.estimator.measure(
                previous.left, previous.right, frame.left, camera, prepared=previous.prepared,
                **self.estimator.guides(previous.prior_source(header.seq), previous.seq))
            # the depth map is known once the front end is done: encode it while the geometry runs
            depth, motion = concurrently(lambda: self._encoded_depth(measurement),
                                         lambda: self.estimator.solve(measurement))
        except ImageError as exc:
            state.fail(f"previous frame was rejected: {exc}")
            self._publish_error(vehicle, header, item, "wrong_shape", str(exc))
            return
        except Exception as exc:
            log.exception("estimator failed", extra={"worker_id": self.worker_id, "vehicle_id": vehicle})
            state.fail("the estimator failed on the previous frame")
            self._publish_error(vehicle, header, item, "internal", f"estimator failed: {type(exc).__name__}: {exc}")
            return
        state.advance(header.seq, frame.left, frame.right, camera, motion.pose, self.estimator.may_guide(motion))
        timings.update({f"estimator_{k}": v for k, v in motion.timings_ms.items()})
        self.stats[motion.status] += 1
        result = ResultHeader(
            status=motion.status, reason=motion.reason, prev_seq=previous.seq, pose=pose_list(motion.pose),
            v=[float(x) for x in motion.v], w=[float(x) for x in motion.w],
            accumulated_pose=pose_list(state.accumulated), origin_seq=state.origin_seq,
            inlier_ratio=float(motion.inlier_ratio), timings_ms=self._finish(timings, started),
            refined_poses=self._refined_poses(state), **base,
        )
        self._publish(vehicle, result, motion.inlier_mask if self.settings.send_mask else None, depth,
                      motion.valid_mask if self.settings.send_valid_mask else None)
        if self.foxglove is not None:
            self._show_in_foxglove(vehicle, header, previous.left, motion, state.accumulated)
        # the windowed refinement once the answer is out: what it changes goes with the vehicle's next answer
        if state.window is None:
            state.window = self.estimator.pose_window()  # None when the window is off
        state.refine(previous.seq, header.seq, measurement.output.flow, measurement.output.disparity, motion,
                     measurement.camera)

    def _show_in_foxglove(self, vehicle: str, header: FrameHeader, left: np.ndarray, motion: Any,
                          pose: np.ndarray) -> None:
        """The answered pair on the vehicle's live Foxglove channels (after the answer: never in its way)."""
        from egomotion.foxglove.channels import PairView

        try:
            self.foxglove.log(vehicle, PairView(pose=pose, stamp_s=header.capture_time, left=left,
                                                inlier_mask=motion.inlier_mask, valid_mask=motion.valid_mask,
                                                depth=motion.depth))
        except Exception:  # a viewer's trouble must not stop the vehicle's results
            log.exception("could not show a result in Foxglove", extra={"worker_id": self.worker_id,
                                                                        "vehicle_id": vehicle})

    @staticmethod
    def _refined_poses(state: VehicleState) -> list[RefinedPose] | None:
        """The poses the vehicle's window refined after its previous answer, for this answer (None: none)."""
        refined = state.take_refined()
        return [RefinedPose(prev_seq=a, seq=b, pose=pose_list(pose)) for a, b, pose in refined] or None

    @staticmethod
    def _finish(timings: dict[str, float], started: float) -> dict[str, float]:
        timings["worker_total"] = timings.get("queue", 0.0) + (time.time() - started) * 1e3
        return timings

    # --------------------------------------------------------------------------------------- publishing

    def _publishers_for(self, vehicle: str) -> tuple[Any, Any]:
        pair = self._publishers.get(vehicle)
        if pair is None:
            # BLOCK: a result is never dropped by a full queue (results are small; the vehicle paces frames).
            pair = tuple(self._session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                         for key in (keys.motion_key(vehicle), keys.errors_key(vehicle)))
            self._publishers[vehicle] = pair
        return pair

    def _encoded_depth(self, measurement: Measurement) -> EncodedDepth | None:
        """The step's depth map in the result's encoding (the same map ``Motion.depth`` holds), if sent."""
        if not self.settings.send_depth:
            return None
        depth = measurement.camera.depth_from_disparity(measurement.output.disparity)
        return encode_depth_blob(depth, self.settings.depth_encoding)

    def _publish(self, vehicle: str, header: ResultHeader, mask: np.ndarray | None = None,
                 depth: np.ndarray | EncodedDepth | None = None, valid_mask: np.ndarray | None = None) -> None:
        header = header.model_copy(update={"published_time": time.time()})
        payload = encode_result(header, mask, depth, self.settings.depth_encoding, valid_mask)
        motion_pub, errors_pub = self._publishers_for(vehicle)
        (errors_pub if header.status == "error" else motion_pub).put(payload)

    def _publish_skipped(self, vehicle: str, header: FrameHeader, item: Pending, reason: str) -> None:
        self.stats["skipped"] += 1
        self._publish(vehicle, ResultHeader(
            vehicle_id=vehicle, seq=header.seq, status="skipped", reason=reason, capture_time=header.capture_time,
            worker_id=self.worker_id, received_time=item.received))

    def _publish_error(self, vehicle: str, header: FrameHeader | None, item: Pending, code: str, text: str) -> None:
        self.stats["error"] += 1
        log.warning("rejected frame %s: %s: %s", header.seq if header else "?", code, text,
                    extra={"worker_id": self.worker_id, "vehicle_id": vehicle})
        self._publish(vehicle, ResultHeader(
            vehicle_id=vehicle, seq=None if header is None else header.seq, status="error", error_code=code,
            reason=text, capture_time=None if header is None else header.capture_time, worker_id=self.worker_id,
            received_time=item.received))


STALLED = 3  # run_worker's return value (and `egomotion worker`'s exit status) when the processing loop stalled


def run_worker(settings: WorkerSettings, stop_event: threading.Event | None = None,
               estimator: Estimator | None = None, on_ready: Callable[[Worker], None] | None = None,
               session: Any = None) -> int:
    """Serve until ``stop_event`` is set (forever if ``None``) or the processing loop stalls.

    ``on_ready(worker)`` is called once the worker is announced and serving. Returns 0 when stopped, ``STALLED``
    (3) when the loop stayed silent for ``heartbeat_timeout_s``: a wedged thread cannot be stopped, so the process
    (``egomotion worker``, restarted by its supervisor) or ``worker.supervisor`` (``egomotion serve``) starts anew.
    """
    stop_event = stop_event or threading.Event()
    worker = Worker(settings, estimator, session).start()
    try:
        if on_ready is not None:
            on_ready(worker)
        while not stop_event.wait(0.25):
            if worker.stalled:
                return STALLED
    finally:
        worker.stop()
    return 0
