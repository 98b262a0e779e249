"""Which live worker serves which vehicle (``egomotion.protocol.sharding``), and the membership one worker sees.

Every worker sees the same liveliness tokens, so every worker computes the same owner for a vehicle without
talking to the others (rendezvous hashing, ``egomotion/protocol/sharding.py``).
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field

from egomotion.protocol.sharding import assignment, owner, score

__all__ = ["Membership", "assignment", "owner", "score"]


@dataclass
class Membership:
    """The live workers and vehicles one worker has seen (thread-safe; fed by liveliness callbacks)."""

    me: str
    workers: set[str] = field(default_factory=set)
    vehicles: set[str] = field(default_factory=set)
    version: int = 0  # bumped at every change, so the control loop knows when to recompute
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def __post_init__(self) -> None:
        self.workers.add(self.me)  # a worker always counts itself, even before its own token echoes back

    def update(self, kind: str, member: str, alive: bool) -> bool:
        """Record a token appearing (``alive``) or disappearing; ``kind`` is "worker" or "vehicle"."""
        with self._lock:
            group = self.workers if kind == "worker" else self.vehicles
            if kind == "worker" and member == self.me:
                return False
            before = member in group
            if alive:
                group.add(member)
            else:
                group.discard(member)
            changed = before != alive
            if changed:
                self.version += 1
            return changed

    def snapshot(self) -> tuple[int, frozenset[str], frozenset[str]]:
        with self._lock:
            return self.version, frozenset(self.workers), frozenset(self.vehicles)

    def owned(self) -> set[str]:
        """Vehicles this worker serves now."""
        _, workers, vehicles = self.snapshot()
        return {v for v in vehicles if owner(v, workers) == self.me}
