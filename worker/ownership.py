"""Which vehicles this worker serves: the control thread follows the liveliness tokens, recomputes the owner of every
vehicle (rendezvous hashing, ``worker.sharding``), keeps to ``max_vehicles`` and subscribes to / leaves the frames
of the vehicles it gains / loses. With ``answer_refused`` it subscribes to the vehicles it owns beyond
``max_vehicles`` too, only for the processing thread to answer each of their frames ``refused``."""
from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from typing import Any, Callable

from egomotion.protocol import keys

from .sharding import Membership, owner

log = logging.getLogger("egomotion.worker")


class Ownership:
    """The vehicles one worker owns. ``subscribe(vehicle)`` declares the vehicle's frame subscriber (returned, to be
    undeclared on release); ``release(vehicle, reason, at)`` hands a lost vehicle to the processing thread."""

    def __init__(self, worker_id: str, max_vehicles: int, subscribe: Callable[[str], Any],
                 release: Callable[[str, str, float], None], stats: Counter[str],
                 answer_refused: bool = False) -> None:
        self.worker_id = worker_id
        self.answer_refused = answer_refused
        self.max_vehicles = max_vehicles
        self.membership = Membership(worker_id)
        self.changed = threading.Event()
        self.ready = threading.Event()  # set once the first assignment is done
        self.stats = stats
        self._subscribe = subscribe
        self._release_to = release
        self._lock = threading.Lock()
        self._acquired: dict[str, str] = {}  # vehicle -> why this worker owns it (control -> processing)
        self._subscribers: dict[str, Any] = {}  # control thread only
        self._owned: set[str] = set()
        self._refused: set[str] = set()  # owned by hashing, beyond max_vehicles (written together with _owned)

    def member(self, kind: str, key: str, alive: bool) -> None:
        """A liveliness token of a ``kind`` ("worker" or "vehicle") appeared (``alive``) or went."""
        member = keys.worker_of(key) if kind == "worker" else keys.vehicle_of(key)
        if member is not None and self.membership.update(kind, member, alive):
            self.changed.set()

    def served(self) -> tuple[list[str], list[str]]:
        """(vehicles served, vehicles refused beyond ``max_vehicles``), sorted."""
        with self._lock:
            return sorted(self._owned), sorted(self._refused)

    def is_refused(self, vehicle: str) -> bool:
        """True while ``vehicle`` is owned by hashing but beyond ``max_vehicles`` (its frames are answered
        ``refused``)."""
        with self._lock:
            return vehicle in self._refused

    def acquired_reason(self, vehicle: str) -> str:
        """Why this worker serves ``vehicle`` ("appeared" or "reassigned: ..."), reported at its first reset."""
        with self._lock:
            return self._acquired.get(vehicle, "appeared")

    def run(self, stop: threading.Event) -> None:
        """The control thread's loop until ``stop``."""
        seen_version = -1
        previous_workers: frozenset[str] | None = None
        previous_vehicles: frozenset[str] = frozenset()
        while not stop.is_set():
            self.changed.wait(0.5)
            self.changed.clear()
            if stop.is_set():
                break
            version, workers, vehicles = self.membership.snapshot()
            if version == seen_version:
                self.ready.set()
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
            heard = refused if self.answer_refused else set()
            for vehicle in sorted(heard - set(self._subscribers)):
                self._subscribers[vehicle] = self._subscribe(vehicle)
            for vehicle in sorted((self._owned | self._refused) - owned - heard):
                if vehicle not in self._subscribers:
                    continue
                new_owner = owner(vehicle, workers) if vehicle in vehicles else None
                self._release(vehicle, f"vehicle moved to worker {new_owner}" if new_owner else "vehicle left")
            with self._lock:  # together: the status never shows a refused vehicle freed but not yet served
                self._owned, self._refused = owned, refused
            previous_workers, previous_vehicles = workers, vehicles
            self.ready.set()

    def _within_capacity(self, mine: set[str]) -> tuple[set[str], set[str]]:
        """(served, refused): at most ``max_vehicles`` of the vehicles this worker owns, those it serves already
        first (a new vehicle never displaces one being served), then by id. A newly refused one is logged once."""
        limit = self.max_vehicles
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
        if vehicle not in self._subscribers:  # a refused vehicle answered so far is subscribed already
            self._subscribers[vehicle] = self._subscribe(vehicle)
        log.info("serving vehicle (%s)", reason, extra={"worker_id": self.worker_id, "vehicle_id": vehicle})

    def _release(self, vehicle: str, reason: str) -> None:
        subscriber = self._subscribers.pop(vehicle, None)
        if subscriber is not None:
            subscriber.undeclare()
        self._release_to(vehicle, reason, time.time())
        log.info("released vehicle (%s)", reason, extra={"worker_id": self.worker_id, "vehicle_id": vehicle})

    def subscribers(self) -> list[Any]:
        """The frame subscribers declared now (for the worker to undeclare when it stops)."""
        return list(self._subscribers.values())
