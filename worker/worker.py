"""The zenoh inference worker: frames of the vehicles it owns in, results out. ``Worker`` wires the parts together.

Threads (zenoh callbacks never wait on the estimator):
- zenoh callbacks only copy the payload into the vehicle's inbox and schedule the vehicle (``worker.inbox``);
- the *processing* thread takes vehicles round-robin, skips or queues per policy, decodes, runs the Estimator
  and publishes results (``worker.serving``, ``worker.vehicle_step``, ``worker.publishing``);
- the *control* thread follows liveliness changes, recomputes which vehicles this worker owns (rendezvous
  hashing, ``worker.sharding``) and declares / undeclares the per-vehicle frame subscribers (``worker.ownership``);
- the *watchdog* thread follows the processing thread's heartbeat and withdraws the worker's token when it stalls
  (``worker.watchdog``).
- with ``adapt_vehicles``, the *adaptation* thread fine-tunes the vehicles' models on their recent frames, one round
  at a time, and hands each outcome back to the processing thread, which swaps the weights (``worker.adaptation``).
"""
from __future__ import annotations

import json
import logging
import os
import queue
import re
import secrets
import socket
import threading
import time
from collections import Counter
from typing import Any, Callable

import zenoh

from egomotion.estimator import Estimator
from egomotion.estimator_options import EstimatorOptions
from egomotion.protocol import DROP_STATUSES, FrameLimits, keys
from egomotion.security.identity import checked_worker_id, client_certificate_name
from egomotion.settings.streaming import WorkerSettings

from .adaptation import Adapter
from .context import ServingContext
from .inbox import Inbox
from .load import AnswerWindow, serve_metrics
from .ownership import Ownership
from .publishing import ResultPublisher
from .serving import Processing
from .vehicle_step import VehicleStep
from .watchdog import Heartbeat

log = logging.getLogger("egomotion.worker")


def default_worker_id() -> str:
    """``host-pid-xxxx``, restricted to the characters a key-expression chunk allows (with a certificate, the
    worker serves as ``host-pid-xxxx.NAME``: ``egomotion.security.identity``)."""
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname()) or "worker"
    return f"{host[:40]}-{os.getpid()}-{secrets.token_hex(2)}".lstrip("-._") or f"worker-{secrets.token_hex(4)}"


def estimator_from_settings(settings: WorkerSettings) -> Estimator:
    """The Estimator the worker settings describe (``EstimatorOptions``: the one recipe of every face)."""
    return EstimatorOptions.from_fields(settings).build()


class Worker:
    """One inference worker. ``start()`` joins zenoh and serves; ``stop()`` leaves (its vehicles move on).

    A worker that opens its own session with a client certificate (``zenoh_config_file``) serves under an id of
    that certificate (``egomotion.security.identity``: ``NAME`` or ``INSTANCE.NAME``, derived when ``worker_id``
    is unset); another ``worker_id`` raises ``WorkerIdentityError`` (a ``ValueError``), since the router would
    refuse everything it publishes."""

    def __init__(self, settings: WorkerSettings, estimator: Estimator | None = None, session: Any = None) -> None:
        self.settings = settings
        certificate = (client_certificate_name(settings.zenoh_config_file)
                       if session is None and settings.zenoh_config_file is not None else None)
        self.worker_id = checked_worker_id(settings.worker_id, certificate, default_worker_id())
        self.estimator = estimator
        self.device: str | None = None  # settings.device resolved (auto -> cpu / cuda) by start()
        self.limits = FrameLimits(max_bytes=settings.max_frame_bytes, max_pixels=settings.max_image_pixels)
        self.stats: Counter[str] = Counter()
        self.started_at = time.time()
        self.heartbeat = Heartbeat(settings.heartbeat_timeout_s)
        self._session = session
        self._own_session = session is None
        self._work: queue.Queue[tuple] = queue.Queue()
        self.inbox = Inbox(self._work, settings.max_queue, self.limits.max_bytes, self.stats)
        self.ownership = Ownership(self.worker_id, settings.max_vehicles, self._subscribe,
                                   lambda vehicle, reason, at: self._work.put(("release", vehicle, reason, at)),
                                   self.stats, answer_refused=settings.answer_refused)
        self.answers = AnswerWindow()
        self.metrics_port: int | None = None  # the port the metrics endpoint bound (start(), metrics_port set)
        self._metrics_server: Any = None
        self.membership = self.ownership.membership
        self._results: ResultPublisher | None = None  # with the session, in start()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._declared: list[Any] = []
        self._token: Any = None
        self.foxglove: Any = None  # the live Foxglove server (settings.foxglove), started by start()
        self.adapter: Adapter | None = None  # the vehicles' background adaptation (settings.adapt_vehicles)

    # ------------------------------------------------------------------------------------------ lifecycle

    def start(self) -> "Worker":
        """Build the Estimator (if not given), join zenoh, announce the worker, start serving."""
        from egomotion.transport import open_session

        if self.estimator is None:
            self.estimator = estimator_from_settings(self.settings)
        if self.settings.foxglove is not None and self.foxglove is None:
            self._start_foxglove()  # before joining zenoh: a worker never serves without the viewer it was asked for
        self.device = EstimatorOptions.from_fields(self.settings).resolved_device()
        if self.settings.adapt_vehicles and self.adapter is None:  # before joining zenoh: a wrong front end stops it
            self.adapter = Adapter(self.settings, self.estimator, self._estimator_on,
                                   lambda vehicle, outcome: self._work.put(("adapted", vehicle, outcome)),
                                   self.worker_id).start()
        if self._session is None:
            self._session = open_session(self.settings)
        session = self._session
        self._results = ResultPublisher(session, self.worker_id, self.settings.depth_encoding, self.stats,
                                        self.answers, self.settings.legacy_drop_status)
        context = ServingContext(self.settings, self.worker_id, self.stats, self._results)
        processing = Processing(context, self._work, self.inbox, self.ownership,
                                VehicleStep(context, self.estimator, self.limits, self.foxglove, self.adapter),
                                self.heartbeat)
        liveliness = session.liveliness()
        self._declared.append(liveliness.declare_subscriber(keys.WORKER_TOKENS, self._on_worker_token, history=True))
        self._declared.append(liveliness.declare_subscriber(keys.VEHICLE_TOKENS, self._on_vehicle_token, history=True))
        # The current members, synchronously, so that the first assignment already sees the other workers.
        for key_expr, kind in ((keys.WORKER_TOKENS, "worker"), (keys.VEHICLE_TOKENS, "vehicle")):
            for reply in liveliness.get(key_expr, timeout=2.0):
                if reply.ok is not None:
                    self.ownership.member(kind, str(reply.ok.key_expr), alive=True)
        self._declared.append(session.declare_queryable(keys.worker_status_key(self.worker_id), self._on_status_query))
        self._token = liveliness.declare_token(keys.worker_token_key(self.worker_id))
        self.heartbeat.beat()
        for name, target in (("processing", lambda: processing.run(self._stop)),
                             ("control", lambda: self.ownership.run(self._stop)),
                             ("watchdog", lambda: self.heartbeat.watch(self._stop, self._withdraw_token,
                                                                       self.worker_id))):
            thread = threading.Thread(target=target, name=f"egomotion-worker-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        self.ownership.changed.set()
        self.ownership.ready.wait(5.0)
        if self.settings.metrics_port is not None:
            self._metrics_server, self.metrics_port = serve_metrics(
                self.worker_id, self.load, self.settings.metrics_port, self.settings.metrics_host)
        log.info("worker serving via %s (frontend %s, model %s, size %s, device %s, policy %s)",
                 ", ".join(self.settings.zenoh_connect) or self.settings.zenoh_mode, self.estimator.frontend.name,
                 self.estimator.frontend.model_id, self.settings.size, self.device,
                 self.settings.behind_policy,
                 extra={"worker_id": self.worker_id})
        return self

    def stop(self) -> None:
        """Stop serving and leave zenoh (idempotent). The token disappears, so the vehicles move to survivors."""
        if self._stop.is_set():
            return
        self._stop.set()
        self.ownership.changed.set()
        for thread in self._threads:
            thread.join(timeout=1.0 if self.stalled else 10.0)  # a wedged loop never joins: do not wait for it
        publishers = self._results.entities() if self._results is not None else []
        for entity in [*self.ownership.subscribers(), *self._declared, *publishers, self._token]:
            try:
                if entity is not None:
                    entity.undeclare()
            except Exception:  # already gone with the session
                pass
        if self._own_session and self._session is not None:
            self._session.close()
        if self.foxglove is not None:
            self.foxglove.stop()
        if self.adapter is not None:
            self.adapter.stop()
        if self._metrics_server is not None:
            self._metrics_server.shutdown()
            self._metrics_server.server_close()
        log.info("worker stopped", extra={"worker_id": self.worker_id})

    def _estimator_on(self, checkpoint: str) -> Estimator:
        """An Estimator of the worker's settings on other weights (a vehicle's adapted ones)."""
        return EstimatorOptions.from_fields({**self.settings.model_dump(), "checkpoint": checkpoint}).build()

    def _start_foxglove(self) -> None:
        """The live Foxglove server of ``settings.foxglove``; an ``OSError`` (its port taken) is raised."""
        from egomotion.foxglove.live import LiveServer

        self.foxglove = LiveServer(self.settings.foxglove, name=f"egomotion worker {self.worker_id}")
        log.info("Foxglove live server on ws://%s", self.foxglove.address, extra={"worker_id": self.worker_id})

    def __enter__(self) -> "Worker":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def stalled(self) -> bool:
        """True once the processing loop stayed silent for ``heartbeat_timeout_s`` (the token is withdrawn)."""
        return self.heartbeat.stalled

    def heartbeat_age_s(self) -> float:
        """Seconds since the processing loop last came round."""
        return self.heartbeat.age_s()

    def _withdraw_token(self) -> None:
        """The processing loop stalled: the vehicles move to the other workers (a stall is final)."""
        try:
            self._token.undeclare()
        except Exception:  # the session is closing anyway
            log.debug("token undeclare failed", exc_info=True)

    def load(self) -> dict:
        """How loaded the worker is now: its backlog, its answers of the last minute (rate, share dropped) and of
        all time by status, the vehicles it serves and refuses (the Prometheus gauges: ``worker.load``)."""
        backlog, longest = self.inbox.backlog()
        answers_per_s, drop_ratio = self.answers.rates()
        owned, refused = self.ownership.served()
        counted = ("ok", "no_estimate", "skipped", "error", *DROP_STATUSES)
        return {"backlog_frames": backlog, "max_vehicle_backlog": longest, "answers_per_s": round(answers_per_s, 3),
                "drop_ratio": round(drop_ratio, 4), "served": len(owned), "refused": len(refused),
                "answers": {status: self.stats.get(status, 0) for status in counted}}

    def status(self) -> dict:
        """JSON-able status (also served on ``egomotion/v1/workers/{id}/status``)."""
        _, workers, vehicles = self.membership.snapshot()
        owned, refused = self.ownership.served()
        load = self.load()
        return {
            "worker_id": self.worker_id, "protocol": 1, "uptime_s": round(time.time() - self.started_at, 3),
            "live_workers": sorted(workers), "live_vehicles": sorted(vehicles), "owned_vehicles": owned,
            "refused_vehicles": refused, "max_vehicles": self.settings.max_vehicles,
            "pending_frames": self.inbox.pending(), "stats": dict(self.stats),
            "healthy": not self.stalled, "heartbeat_age_s": round(self.heartbeat_age_s(), 3),
            "heartbeat_timeout_s": self.settings.heartbeat_timeout_s,
            "frontend": self.estimator.frontend.name if self.estimator else None,
            "model_id": self.estimator.frontend.model_id if self.estimator else None,
            "size": self.settings.size, "device": self.device, "behind_policy": self.settings.behind_policy,
            "max_age_ms": self.settings.max_age_ms, "answers_per_s": load["answers_per_s"],
            "drop_ratio": load["drop_ratio"], "max_vehicle_backlog": load["max_vehicle_backlog"],
            **({"adaptation": self.adapter.status()} if self.adapter is not None else {}),
        }

    # ----------------------------------------------------------------------------------- zenoh callbacks

    def _on_worker_token(self, sample: Any) -> None:
        self.ownership.member("worker", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _on_vehicle_token(self, sample: Any) -> None:
        self.ownership.member("vehicle", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _on_status_query(self, query: Any) -> None:
        try:
            query.reply(keys.worker_status_key(self.worker_id), json.dumps(self.status()).encode())
        except Exception:  # a vanished querier must not disturb serving
            log.debug("status reply failed", exc_info=True)

    def _subscribe(self, vehicle: str) -> Any:
        """The vehicle's frame subscriber (control thread): a zenoh callback only copies the frame into the inbox."""
        return self._session.declare_subscriber(
            keys.frames_key(vehicle), lambda sample, v=vehicle: self.inbox.put(v, sample.payload.to_bytes(),
                                                                                time.time()))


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
