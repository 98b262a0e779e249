"""Which live worker serves which vehicle: rendezvous (highest-random-weight) hashing, part of the protocol.

Every worker sees the same liveliness tokens (``egomotion/v1/workers/*`` and ``egomotion/v1/vehicles/*``),
so every worker computes the same owner for a vehicle without talking to the others: the live worker with
the highest ``blake2b(worker_id + "/" + vehicle_id)``. When a worker dies only its own vehicles move (each to
the survivor with the next-highest score); when one joins it takes over about 1/N of the vehicles. The SDK
computes the same owner to accept results only from it (docs/protocol.md, "Who answers").
"""
from __future__ import annotations

import hashlib
from typing import Iterable


def score(worker_id: str, vehicle_id: str) -> int:
    """Stable across processes and machines (unlike ``hash()``)."""
    digest = hashlib.blake2b(f"{worker_id}/{vehicle_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(vehicle_id: str, workers: Iterable[str]) -> str | None:
    """The live worker that serves ``vehicle_id`` (ties, never expected, broken by worker id)."""
    best: tuple[int, str] | None = None
    for worker in sorted(set(workers)):
        candidate = (score(worker, vehicle_id), worker)
        if best is None or candidate > best:
            best = candidate
    return None if best is None else best[1]


def assignment(vehicles: Iterable[str], workers: Iterable[str]) -> dict[str, str | None]:
    """Owner of every vehicle."""
    live = sorted(set(workers))
    return {v: owner(v, live) for v in sorted(set(vehicles))}
