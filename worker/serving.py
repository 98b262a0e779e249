"""The processing thread: takes vehicles round-robin from the work queue, reads their frames' headers, puts the frames
back in sequence order (``worker.reorder``), applies the overload policy (docs/streaming.md, "Overload") and hands
the chosen ones to the vehicle's step, alone or (a front end that batches) in one forward with other vehicles';
it alone touches per-vehicle state, the Estimator and the publishers.

The overload policy: each vehicle has its bounded queue (``worker.inbox``) and gets its turn in round-robin order,
one frame estimated a turn, so no vehicle waits for another's backlog. Of a vehicle's pending frames the newest is
kept and the older ones are answered ``stale`` ("newest" policy); a frame that waited longer than ``max_age_ms``
is answered ``stale`` too, one pushed out of a full queue ``overloaded``, one of a vehicle beyond ``max_vehicles``
``refused``; each with how late or why. A dropped frame breaks the vehicle's chain of motion priors (the sequence
layer's rule for a skipped frame): the pair that bridges over it is not guided by a motion over another span."""
from __future__ import annotations

import heapq
import logging
import queue
import threading
import time
from typing import Any, Callable

from egomotion.batched import BatchedPair, batches, measure_batch
from egomotion.odometry import SequenceOdometry
from egomotion.protocol import FrameHeader, ProtocolError, decode_frame_header
from egomotion.protocol.envelope import header_prefix

from .adaptation import RoundOutcome
from .context import ServingContext
from .inbox import Inbox, Pending
from .ownership import Ownership
from .reorder import Arrival, Reorder, fingerprint
from .state import VehicleState
from .vehicle_step import PairInWork, VehicleStep
from .watchdog import Heartbeat

log = logging.getLogger("egomotion.worker")


class Processing:
    """The processing loop of one worker (``run`` in its own thread)."""

    def __init__(self, context: ServingContext, work: queue.Queue, inbox: Inbox, ownership: Ownership,
                 step: VehicleStep, heartbeat: Heartbeat) -> None:
        self.settings, self.worker_id, self.stats, self.results = (context.settings, context.worker_id,
                                                                   context.stats, context.results)
        self.work, self.inbox, self.ownership, self.step, self.heartbeat = work, inbox, ownership, step, heartbeat
        self._states: dict[str, VehicleState] = {}
        self._timers: list[tuple[float, str]] = []  # (when, vehicle): held frames to serve anyway
        self.batch_size = self.settings.batch_size if batches(step.estimator) else 1
        self._batch: list[PairInWork] = []  # pairs waiting for one front-end forward (batch_size > 1)
        self._batch_due = 0.0  # when the batch runs even if not full (time.time())

    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop``, beating the heartbeat each time round."""
        while not stop.is_set():
            self.heartbeat.beat()
            due = [self._timers[0][0]] if self._timers else []
            if self._batch:
                due.append(self._batch_due)
            wait = min([0.2, *(max(0.0, when - time.time()) for when in due)])
            try:
                item = self.work.get(timeout=wait)
            except queue.Empty:
                item = None
            self._serve_due()
            if item is not None:
                handler = {"release": self._handle_release, "adapted": self._handle_adapted}.get(item[0], self._turn)
                self._guarded(item[1], handler, *item[1:])
            if self._batch and (len(self._batch) >= self.batch_size or time.time() >= self._batch_due
                                or (self.work.empty() and self.settings.batch_wait_ms == 0)):
                self._guarded("-", self._run_batch)
        self._guarded("-", self._run_batch)  # the pairs already begun are answered before the worker stops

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
        if self.settings.prepare_ahead and self.work.empty() and not self._batch:
            self.step.prepare_ahead(vehicle, self._states.get(vehicle))

    def _handle_vehicle(self, vehicle: str) -> None:
        if self.ownership.is_refused(vehicle):
            for item in self.inbox.take(vehicle, one=False):
                self._each_frame(vehicle, None, item, self._refuse, vehicle, item)
            return
        state = self._state(vehicle)
        for item in self.inbox.take(vehicle, one=self.settings.behind_policy == "queue"):
            self._each_frame(vehicle, None, item, self._offer, vehicle, item, state)
        self._serve_in_order(vehicle, state)

    def _each_frame(self, vehicle: str, header: FrameHeader | None, item: Pending, action: Callable[..., None],
                    *args: Any) -> None:
        """Run ``action`` on one frame: a failure answers that frame (``internal``) and the frames behind it are
        still served."""
        try:
            action(*args)
        except Exception as exc:
            self.stats["internal_errors"] += 1
            log.exception("unexpected failure on one frame", extra={"worker_id": self.worker_id,
                                                                    "vehicle_id": vehicle})
            self.results.error(vehicle, header, item, "internal", f"worker failed on this frame: "
                                                                  f"{type(exc).__name__}: {exc}")

    def _offer(self, vehicle: str, item: Pending, state: VehicleState) -> None:
        """Read one received frame's header and hand it to the vehicle's reorder buffer (or answer why not)."""
        try:
            header = decode_frame_header(item.payload)
            if header.vehicle_id != vehicle:
                raise ProtocolError("malformed", f"header vehicle_id {header.vehicle_id!r} differs from the "
                                                 f"key's vehicle {vehicle!r}")
        except ProtocolError as exc:
            code = "oversized" if item.oversize is not None else exc.code
            text = (f"frame is {item.oversize} bytes, the limit is {self.inbox.max_bytes}"
                    if item.oversize is not None else exc.detail)
            self.results.error(vehicle, None, item, code, text)
            return
        verdict = state.order.offer(Arrival(header.seq, item.received, (item, header)),
                                    fingerprint(header_prefix(item.payload)), header.capture_time)
        if verdict == "duplicate":  # the first copy is (or will be) answered: one answer per frame
            self.stats["duplicates"] += 1
            log.info("dropped a duplicate of frame %d", header.seq,
                     extra={"worker_id": self.worker_id, "vehicle_id": vehicle})
        elif verdict == "retry":
            self.stats["retries"] += 1
            log.info("another copy of rejected frame %d: serving it", header.seq,
                     extra={"worker_id": self.worker_id, "vehicle_id": vehicle})
        elif verdict == "late":
            self.stats["late"] += 1
            self.results.skipped(vehicle, header, item, f"late: arrived after seq {state.order.next_seq - 1} "
                                                        f"was served (frames are never paired backwards)")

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
        candidates = [i for i, (item, _) in enumerate(entries) if not item.flagged]
        chosen = set(candidates) if self.settings.behind_policy == "queue" else set(candidates[-1:])
        newest = entries[candidates[-1]][1].seq if candidates else None
        for i, arrival in enumerate(released):
            item, header = arrival.item
            if not arrival.retry:  # a retry's sequence number was seen with its first copy
                state.observe(header.seq)
            self._each_frame(vehicle, header, item, self._serve_one, vehicle, header, item, state,
                             "process" if i in chosen else "skip", newest)

    def _serve_one(self, vehicle: str, header: FrameHeader, item: Pending, state: VehicleState, action: str,
                   newest: int | None) -> None:
        """Answer one released frame: report a flagged one, drop one that is not chosen or waited too long, or
        process it (at once, or in the next batch)."""
        if any(pair.vehicle == vehicle for pair in self._batch):  # this frame follows the vehicle's batched pair
            self._run_batch()
        waited_ms = (time.time() - item.received) * 1e3
        max_age = self.settings.max_age_ms
        if item.oversize is not None:
            self.results.error(vehicle, header, item, "oversized",
                               f"frame is {item.oversize} bytes, the limit is {self.inbox.max_bytes}")
        elif item.overflow:
            self._drop(state, vehicle, header, item, "overloaded", f"worker behind: more than "
                       f"{self.settings.max_queue} frames pending for this vehicle")
        elif action == "skip":
            self._drop(state, vehicle, header, item, "stale", f"worker behind: superseded by newer frame seq "
                       f"{newest} after waiting {waited_ms:.0f} ms", waited_ms)
        elif max_age and waited_ms > max_age:
            self._drop(state, vehicle, header, item, "stale", f"worker behind: waited {waited_ms:.0f} ms, over "
                       f"max_age_ms {max_age:g}", waited_ms)
        elif self.batch_size > 1:
            pair = self.step.begin(vehicle, header, item, state)
            if pair is False:
                state.order.reopen(header.seq)
            elif isinstance(pair, PairInWork):
                if not self._batch:
                    self._batch_due = time.time() + self.settings.batch_wait_ms / 1e3
                self._batch.append(pair)
        elif not self.step.process(vehicle, header, item, state):
            state.order.reopen(header.seq)  # its content was bad, not its header: a whole copy may follow

    def _drop(self, state: VehicleState, vehicle: str, header: FrameHeader, item: Pending, status: str,
              reason: str, late_ms: float | None = None) -> None:
        """Answer a frame the overload policy dropped; the vehicle's chain of motion priors breaks there (the pair
        bridging over the frame spans more frames than the motion before it)."""
        state.odometry.break_chain()
        self.results.dropped(vehicle, header, item, status, reason, late_ms)

    def _refuse(self, vehicle: str, item: Pending) -> None:
        """Answer a frame of a vehicle beyond ``max_vehicles`` ``refused`` (its header read, nothing decoded)."""
        try:
            header = decode_frame_header(item.payload)
        except ProtocolError as exc:
            self.results.error(vehicle, None, item, exc.code, exc.detail)
            return
        self.results.dropped(vehicle, header, item, "refused", f"worker {self.worker_id} serves "
                             f"{self.settings.max_vehicles} vehicles already (max_vehicles); more workers are needed")

    def _run_batch(self) -> None:
        """One front-end forward for the pairs waiting (several vehicles'), then each pair's geometry and answer;
        if the batched forward fails, each pair is measured alone (so that only a bad pair is answered so)."""
        pairs, self._batch = self._batch, []
        if not pairs:
            return
        # one forward per estimator: a vehicle with its own adapted weights is batched with none but itself; a
        # chain's restart (guided by its own sparse estimate) is measured alone
        groups: dict[int, list[tuple[PairInWork, BatchedPair]]] = {}
        alone: list[PairInWork] = []
        for pair in pairs:
            batched = self.step.batched_pair(pair)
            if batched is None:
                alone.append(pair)
            else:
                groups.setdefault(id(pair.state.estimator), []).append((pair, batched))
        for pair in alone:
            self._each_frame(pair.vehicle, pair.header, pair.item, self.step.finish, pair, self.step.measure(pair))
        for group in groups.values():
            members = [pair for pair, _ in group]
            try:
                measurements: list = measure_batch(members[0].state.estimator, [batched for _, batched in group])
                self.stats["batches"] += 1
                self.stats["batched_pairs"] += len(group)
            except Exception:
                log.debug("batched front end failed: measuring each pair alone", exc_info=True,
                          extra={"worker_id": self.worker_id})
                measurements = [self.step.measure(pair) for pair in members]
            for pair, measurement in zip(members, measurements):
                self._each_frame(pair.vehicle, pair.header, pair.item, self.step.finish, pair, measurement)

    def _state(self, vehicle: str) -> VehicleState:
        state = self._states.get(vehicle)
        if state is None:
            order = Reorder(self.settings.reorder_window, self.settings.reorder_wait_ms / 1e3)
            state = self._states[vehicle] = VehicleState(vehicle, SequenceOdometry(self.step.estimator),
                                                         acquired=self.ownership.acquired_reason(vehicle), order=order)
        return state

    def _handle_release(self, vehicle: str, reason: str, at: float) -> None:
        self._run_batch()  # a pair of the vehicle in the batch is answered before its state goes
        for item in self.inbox.drop_received_until(vehicle, at):  # received but never to be served: say so
            try:
                header = decode_frame_header(item.payload)
            except ProtocolError:
                continue
            self.results.skipped(vehicle, header, item, reason)
        state = self._states.pop(vehicle, None)
        for arrival in state.order.drain() if state is not None else ():  # held for a missing frame
            item, header = arrival.item
            self.results.skipped(vehicle, header, item, reason)
        self.results.forget(vehicle)
        if self.step.adapter is not None:  # its adaptation stops, its own weights go
            self.step.adapter.forget(vehicle, None if state is None else state.adaptation)

    def _handle_adapted(self, vehicle: str, outcome: RoundOutcome) -> None:
        """An adaptation round of the vehicle ended: count it, and on a swap its next pairs use the new weights
        (a pair of it in the batch is answered first, with the weights it began with)."""
        if any(pair.vehicle == vehicle for pair in self._batch):
            self._run_batch()
        state = self._states.get(vehicle)
        self.stats[f"adaptation_{outcome.report.outcome}"] += 1
        if self.step.adapter.apply(vehicle, None if state is None else state.adaptation, outcome):
            state.use_estimator(outcome.estimator)
