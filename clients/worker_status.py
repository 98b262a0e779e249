"""The live workers as a client sees them: each one's JSON status, queried on zenoh."""
from __future__ import annotations

import json
import logging
from typing import Any

from egomotion.protocol import keys

log = logging.getLogger("egomotion.clients.stream")


def list_workers(session: Any, timeout: float = 2.0) -> list[dict]:
    """The status of every live worker (``egomotion/v1/workers/*/status``), sorted by worker id.

    Each entry has ``worker_id``, ``live_workers``, ``owned_vehicles``, ``stats``, ``frontend``, ``model_id``, ...
    """
    statuses = []
    for reply in session.get(keys.ALL_WORKER_STATUS, timeout=timeout):
        if reply.ok is not None:
            try:
                statuses.append(json.loads(reply.ok.payload.to_bytes()))
            except ValueError:
                log.warning("ignored an invalid worker status on %s", reply.ok.key_expr)
    return sorted(statuses, key=lambda s: s.get("worker_id", ""))
