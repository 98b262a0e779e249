"""``ServiceContext``: everything a request handler needs, built once by ``service.app.create_app`` and reached
through ``service.deps``."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

from egomotion.settings.service import ServiceSettings

from .changes import ChangeFeed
from .executor import JobExecutor
from .metrics import ServiceMetrics
from .models import Check
from .security import KeyRing
from .sessions import SessionStore
from .store import JobStore


@dataclass
class ServiceContext:
    """The service's settings, store, executor, metrics, keys and sessions (``request.app.state.service``)."""

    settings: ServiceSettings
    store: JobStore
    executor: JobExecutor
    metrics: ServiceMetrics
    keys: KeyRing
    extra_checks: dict[str, Callable[[], Check]]
    sessions: SessionStore
    changes: ChangeFeed = field(default_factory=ChangeFeed)  # wakes the events streams (service/changes.py)
    live: Any = None  # the dashboard's VehicleMonitor under ``egomotion serve`` (a zenoh session), else None
