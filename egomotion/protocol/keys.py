"""Zenoh key expressions of protocol v1 (one place; the worker, the SDK and the service use these).

```
egomotion/v1/vehicles/{vehicle}/frames                    vehicle -> worker   frame messages
egomotion/v1/workers/{worker}/vehicles/{vehicle}/motion   worker  -> vehicle  result messages (ok, no_estimate, skipped)
egomotion/v1/workers/{worker}/vehicles/{vehicle}/errors   worker  -> vehicle  result messages with status "error"
egomotion/v1/vehicles/{vehicle}                           liveliness token of a streaming vehicle
egomotion/v1/workers/{worker}                             liveliness token of a live worker
egomotion/v1/workers/{worker}/status                      queryable: the worker's JSON status
```

Everything a worker publishes is in its own key space ``egomotion/v1/workers/{worker}/**``: a secure router lets only
that worker's certificate publish there (``egomotion.security.acl``), so the key of a result names who sent it.
"""
from __future__ import annotations

import re

from .errors import ProtocolError

PREFIX = "egomotion/v1"
# Anchored for pydantic's `pattern=` (Rust regex: `$` is the end of the text). Python code must use
# `is_valid_id` (a full match): with `re.match`, `$` also matches before a trailing newline.
ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"
_ID = re.compile(ID_PATTERN)

ALL_FRAMES = f"{PREFIX}/vehicles/*/frames"
ALL_MOTION = f"{PREFIX}/workers/*/vehicles/*/motion"
ALL_ERRORS = f"{PREFIX}/workers/*/vehicles/*/errors"
RESULT_TOPICS = ("motion", "errors")
VEHICLE_TOKENS = f"{PREFIX}/vehicles/*"
WORKER_TOKENS = f"{PREFIX}/workers/*"
ALL_WORKER_STATUS = f"{PREFIX}/workers/*/status"


def is_valid_id(value: object) -> bool:
    """True when ``value`` is, as a whole, a vehicle or worker id (no trailing newline slips through)."""
    return isinstance(value, str) and _ID.fullmatch(value) is not None


def check_id(value: str, what: str = "vehicle id") -> str:
    """Validate a vehicle or worker id: 1-64 of ``A-Z a-z 0-9 _ . -``, starting alphanumeric.

    Ids become one key-expression chunk, so ``/``, ``*``, ``$``, ``?`` and ``#`` are never allowed.
    """
    if not is_valid_id(value):
        raise ProtocolError("malformed", f"{what} {value!r} is invalid: use 1-64 characters of A-Z a-z 0-9 _ . - "
                                         "starting with a letter or digit")
    return value


def frames_key(vehicle: str) -> str:
    return f"{PREFIX}/vehicles/{check_id(vehicle)}/frames"


def motion_key(worker: str, vehicle: str) -> str:
    """Where ``worker`` publishes its ok / no_estimate / skipped results for ``vehicle``."""
    return f"{worker_space(check_id(worker, 'worker id'))}/vehicles/{check_id(vehicle)}/motion"


def errors_key(worker: str, vehicle: str) -> str:
    """Where ``worker`` publishes its error results for ``vehicle``."""
    return f"{worker_space(check_id(worker, 'worker id'))}/vehicles/{check_id(vehicle)}/errors"


def worker_space(worker: str) -> str:
    """The key prefix a worker publishes under (``worker``: an id, or a key-expression chunk such as ``*``)."""
    return f"{PREFIX}/workers/{worker}"


def vehicle_results(vehicle: str, topic: str) -> str:
    """The subscription to every worker's ``topic`` ("motion" or "errors") results of ``vehicle`` (an id, or ``*``
    for every vehicle)."""
    if topic not in RESULT_TOPICS:
        raise ValueError(f"result topic {topic!r} is not one of {RESULT_TOPICS}")
    chunk = "*" if vehicle == "*" else check_id(vehicle)
    return f"{worker_space('*')}/vehicles/{chunk}/{topic}"


def result_origin(key: str) -> tuple[str, str] | None:
    """(worker, vehicle) of a result key ``egomotion/v1/workers/{worker}/vehicles/{vehicle}/{motion|errors}``,
    else ``None``."""
    parts = str(key).split("/")
    if len(parts) != 7 or parts[:3] != ["egomotion", "v1", "workers"] or parts[4] != "vehicles" \
            or parts[6] not in RESULT_TOPICS or not is_valid_id(parts[3]) or not is_valid_id(parts[5]):
        return None
    return parts[3], parts[5]


def vehicle_token_key(vehicle: str) -> str:
    return f"{PREFIX}/vehicles/{check_id(vehicle)}"


def worker_token_key(worker: str) -> str:
    return f"{PREFIX}/workers/{check_id(worker, 'worker id')}"


def worker_status_key(worker: str) -> str:
    return f"{PREFIX}/workers/{check_id(worker, 'worker id')}/status"


def _chunk(key: str, collection: str, index: int) -> str | None:
    parts = str(key).split("/")
    if len(parts) < index + 1 or parts[0] != "egomotion" or parts[1] != "v1" or parts[2] != collection:
        return None
    value = parts[index]
    return value if is_valid_id(value) else None


def vehicle_of(key: str) -> str | None:
    """The vehicle id in any ``egomotion/v1/vehicles/{vehicle}[/...]`` key, else ``None``."""
    return _chunk(key, "vehicles", 3)


def worker_of(key: str) -> str | None:
    """The worker id in an ``egomotion/v1/workers/{worker}[/...]`` key, else ``None``."""
    return _chunk(key, "workers", 3)
