"""How loaded a worker is, for its status and for an autoscaler: the answers of the last minute by outcome, and the
Prometheus gauges of its backlog and drop rate (served on ``metrics_port``; docs/deployment.md, "Autoscaling")."""
from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Callable, Iterable

from prometheus_client import CollectorRegistry, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from egomotion.protocol import DROP_STATUSES

log = logging.getLogger("egomotion.worker")

WINDOW_S = 60.0  # the drop rate is over the answers of the last minute: long enough to smooth a burst


class AnswerWindow:
    """The answers a worker published in the last ``window_s`` seconds (thread-safe; one entry a second at most)."""

    def __init__(self, window_s: float = WINDOW_S) -> None:
        self.window_s = window_s
        self._lock = threading.Lock()
        self._seconds: deque[list] = deque()  # [second, answers, drops]

    def record(self, status: str, now: float | None = None) -> None:
        """Count one answer (``status``: its result status; a drop is one of ``DROP_STATUSES``)."""
        second = int(time.time() if now is None else now)
        with self._lock:
            if not self._seconds or self._seconds[-1][0] != second:
                self._seconds.append([second, 0, 0])
            entry = self._seconds[-1]
            entry[1] += 1
            entry[2] += status in DROP_STATUSES
            self._trim(second)

    def rates(self, now: float | None = None) -> tuple[float, float]:
        """(answers per second, share of them that were drops) over the window (0, 0 when idle)."""
        now = time.time() if now is None else now
        with self._lock:
            self._trim(int(now))
            answers = sum(e[1] for e in self._seconds)
            drops = sum(e[2] for e in self._seconds)
        return answers / self.window_s, (drops / answers if answers else 0.0)

    def _trim(self, second: int) -> None:
        while self._seconds and self._seconds[0][0] <= second - self.window_s:
            self._seconds.popleft()


class WorkerCollector(Collector):
    """A worker's gauges, read from its live state at each scrape (``load()`` returns the values)."""

    def __init__(self, worker_id: str, load: Callable[[], dict]) -> None:
        self.worker_id = worker_id
        self._load = load

    def collect(self) -> Iterable:
        load = self._load()
        labels, values = ["worker_id"], [self.worker_id]

        def gauge(name: str, text: str, value: float) -> GaugeMetricFamily:
            family = GaugeMetricFamily(name, text, labels=labels)
            family.add_metric(values, value)
            return family

        yield gauge("egomotion_worker_backlog_frames", "frames received and not answered yet, all vehicles",
                    load["backlog_frames"])
        yield gauge("egomotion_worker_max_vehicle_backlog_frames", "the longest per-vehicle queue",
                    load["max_vehicle_backlog"])
        yield gauge("egomotion_worker_drop_ratio", f"share of the last {WINDOW_S:g} s of answers that were stale, "
                                                  "overloaded or refused", load["drop_ratio"])
        yield gauge("egomotion_worker_answers_per_second", f"answers per second over the last {WINDOW_S:g} s",
                    load["answers_per_s"])
        vehicles = GaugeMetricFamily("egomotion_worker_vehicles", "vehicles this worker serves or refuses",
                                     labels=[*labels, "state"])
        vehicles.add_metric([*values, "served"], load["served"])
        vehicles.add_metric([*values, "refused"], load["refused"])
        yield vehicles
        answers = CounterMetricFamily("egomotion_worker_answers", "frames answered, by status",
                                      labels=[*labels, "status"])
        for status, count in sorted(load["answers"].items()):
            answers.add_metric([*values, status], count)
        yield answers


def serve_metrics(worker_id: str, load: Callable[[], dict], port: int, host: str) -> tuple[object, int]:
    """Serve the worker's gauges on ``http://host:port/metrics`` (a thread of this process); returns (server,
    the port bound: ``port`` 0 picks a free one). ``OSError`` when the port is taken."""
    registry = CollectorRegistry()
    registry.register(WorkerCollector(worker_id, load))
    server, thread = start_http_server(port, addr=host, registry=registry)
    bound = server.server_address[1]
    log.info("metrics on http://%s:%d/metrics", host, bound, extra={"worker_id": worker_id})
    return server, bound
