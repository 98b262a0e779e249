"""What the serving parts of one worker share: its settings, its id, its counters and its result publisher."""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from egomotion.settings.streaming import WorkerSettings

from .publishing import ResultPublisher


@dataclass(frozen=True)
class ServingContext:
    """One worker's settings, id, counters (its status's ``stats``) and result publisher."""

    settings: WorkerSettings
    worker_id: str
    stats: Counter[str]
    results: ResultPublisher
