#!/usr/bin/env python3
"""Container health checks of the egomotion images (installed as ``/usr/local/bin/egomotion-healthcheck``).

    egomotion-healthcheck http [URL]   # GET URL (default http://127.0.0.1:$EGOMOTION_PORT/readyz) answers 200
    egomotion-healthcheck worker       # this host's stream worker holds its token and its processing loop runs

Exit status 0 = healthy, 1 = unhealthy (with one line saying why), as Docker's HEALTHCHECK expects.
The worker check joins zenoh with the worker's own settings (the same EGOMOTION_* environment), so it
sees what a vehicle would: a worker that lost its router, hangs before declaring its token, or whose processing
loop stalled (its heartbeat, in the status it answers on zenoh) is unhealthy. ``/readyz`` of ``egomotion serve``
includes its embedded stream worker the same way (``/healthz`` only says that the process answers).
"""
from __future__ import annotations

import os
import re
import socket
import sys
import urllib.error
import urllib.request

TIMEOUT_S = 5.0


def check_http(url: str | None) -> str | None:
    """None when ``url`` answers 200, else the reason."""
    url = url or f"http://127.0.0.1:{os.environ.get('EGOMOTION_PORT', '8000')}/readyz"
    try:
        with urllib.request.urlopen(url, timeout=TIMEOUT_S) as response:  # noqa: S310 (a fixed local URL)
            return None if response.status == 200 else f"{url} answered {response.status}"
    except urllib.error.HTTPError as exc:
        return f"{url} answered {exc.code}"
    except OSError as exc:
        return f"{url} unreachable: {exc}"


def _host_prefix() -> str:
    # worker.worker.default_worker_id() is "<host>-<pid>-<hex>"; a container's hostname is unique per replica.
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname()) or "worker"
    return f"{host[:40]}-"


def check_worker() -> str | None:
    """None when a worker of this host (or ``EGOMOTION_WORKER_ID``) holds its token on the router and its status
    says its processing loop is alive, else why not."""
    import json

    from egomotion.protocol import keys
    from egomotion.settings import load_settings
    from egomotion.settings.streaming import WorkerSettings
    from egomotion.transport import open_session

    settings = load_settings(WorkerSettings)
    session = open_session(settings, wait_s=0)
    try:
        ids = [keys.worker_of(str(reply.ok.key_expr))
               for reply in session.liveliness().get(keys.WORKER_TOKENS, timeout=TIMEOUT_S) if reply.ok is not None]
        ids = [worker for worker in ids if worker]
        if settings.worker_id:
            mine = [settings.worker_id] if settings.worker_id in ids else []
        else:
            mine = [worker for worker in ids if worker.startswith(_host_prefix())]
        if not mine:
            wanted = settings.worker_id or f"{_host_prefix()}*"
            return (f"no live worker token {wanted} on {', '.join(settings.zenoh_connect)} "
                    f"(live: {', '.join(ids) or 'none'})")
        for worker in mine:
            replies = [r.ok for r in session.get(keys.worker_status_key(worker), timeout=TIMEOUT_S) if r.ok]
            if not replies:  # a worker that holds the GIL forever cannot answer either
                return f"worker {worker} holds its token but does not answer its status query"
            status = json.loads(replies[0].payload.to_bytes())
            if not status.get("healthy", False):
                return (f"worker {worker}: processing loop silent for {status.get('heartbeat_age_s')} s "
                        f"(heartbeat_timeout_s {status.get('heartbeat_timeout_s')})")
        return None
    finally:
        session.close()


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("http", "worker"):
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        print("usage: egomotion-healthcheck http [URL] | worker", file=sys.stderr)
        return 2
    try:
        problem = check_http(argv[1] if len(argv) > 1 else None) if argv[0] == "http" else check_worker()
    except Exception as exc:  # a health check reports, it never raises
        problem = f"{type(exc).__name__}: {exc}"
    if problem:
        print(f"unhealthy: {problem}", file=sys.stderr)
        return 1
    print("healthy")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
