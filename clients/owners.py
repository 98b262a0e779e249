"""Which worker may answer for a vehicle, as the SDK sees it: the owner by rendezvous hashing over the live
workers' liveliness tokens (``egomotion.protocol.sharding``, the same function the workers use).

A result is trusted only from the worker that owns its vehicle (docs/protocol.md, "Who answers"). The SDK follows
``egomotion/v1/workers/*`` and accepts a result whose ``worker_id`` is the owner under the live workers now, or was
the owner under a set of live workers that ended less than ``grace_s`` ago (a worker that just handed the vehicle
over still reports the frames it received). A result from a made-up worker, which has no token, never is. Who may
declare worker tokens and publish results is the router's ACL (docs/deployment.md); together they are the check.
"""
from __future__ import annotations

import threading
import time
from typing import Any

from egomotion.protocol import keys
from egomotion.protocol.sharding import owner


class WorkerView:
    """The live workers of one zenoh session (from their liveliness tokens), and who owns which vehicle."""

    def __init__(self, session: Any, grace_s: float = 2.0, prime_timeout_s: float = 2.0) -> None:
        self.grace_s = grace_s
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._live: frozenset[str] = frozenset()
        self._ended: list[tuple[float, frozenset[str]]] = []  # (monotonic end, live set), recent first
        liveliness = session.liveliness()
        self._subscriber = liveliness.declare_subscriber(keys.WORKER_TOKENS, self._on_token, history=True)
        # the tokens there now, before the first result can arrive
        for reply in liveliness.get(keys.WORKER_TOKENS, timeout=prime_timeout_s):
            if reply.ok is not None:
                self._update(str(reply.ok.key_expr), alive=True)

    def _on_token(self, sample: Any) -> None:
        import zenoh

        self._update(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _update(self, key: str, alive: bool) -> None:
        worker = keys.worker_of(key)
        if worker is None:
            return
        with self._lock:
            live = self._live | {worker} if alive else self._live - {worker}
            if live == self._live:
                return
            now = time.monotonic()
            self._ended = [(now, self._live), *((t, s) for t, s in self._ended if now - t < self.grace_s)]
            self._live = live
            self._changed.notify_all()

    @property
    def live(self) -> frozenset[str]:
        with self._lock:
            return self._live

    def owner(self, vehicle_id: str) -> str | None:
        """The worker that serves ``vehicle_id`` now (None: no live worker)."""
        return owner(vehicle_id, self.live)

    def may_answer(self, vehicle_id: str, worker_id: str) -> bool:
        """True when ``worker_id`` owns ``vehicle_id`` now, or did less than ``grace_s`` ago."""
        with self._lock:
            live, ended = self._live, list(self._ended)
        if owner(vehicle_id, live) == worker_id:
            return True
        now = time.monotonic()
        return any(now - t < self.grace_s and owner(vehicle_id, s) == worker_id for t, s in ended)

    def wait_for_any(self, timeout: float) -> bool:
        """Block until at least one worker token is known (False after ``timeout``)."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while not self._live:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(remaining)
            return True

    def close(self) -> None:
        try:
            self._subscriber.undeclare()
        except Exception:  # the session is gone already
            pass
