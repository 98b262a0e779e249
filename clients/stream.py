"""Streaming SDK: publish stereo frames as a vehicle, receive the workers' results (protocol v1 over zenoh).

```python
from clients.stream import VehicleClient
with VehicleClient("car-7", camera, settings) as client:   # settings: egomotion.settings.streaming.StreamSettings
    client.wait_for_worker(timeout=10)
    result = client.request(left, right, timeout=5)          # send one pair, wait for its answer
    print(result.status, result.pose, result.latency_s)
```

- ``FramePublisher``: numpy arrays or image files in (``send``/``send_files``, ``asend`` for asyncio).
- ``ResultSubscriber``: results of one vehicle or all (``"*"``): a callback, ``get``/``wait_for`` with timeouts,
  ``async for result in subscriber.stream(timeout=...)``.
- ``VehicleClient``: both on one session, with end-to-end latency and ``request``/``arequest``.
- ``Trajectory``: absolute poses from results (holding the last pose across frames without a motion).
- ``list_workers(session)``: the status of every live worker (which vehicles each one serves).

A result is accepted only from the worker that owns its vehicle (rendezvous hashing over the live workers'
liveliness tokens, ``clients.owners``); others are counted in ``ResultSubscriber.rejected_results`` and dropped.

Errors: ``NoWorkerError`` (nobody serves the vehicle), ``ResultTimeout`` (no answer in time), ``FrameRejected``
(``result.raise_for_error()`` on an error result); all are ``StreamError``; the two timeouts are ``TimeoutError`` too.
"""
from __future__ import annotations

from .frame_publisher import FramePublisher
from .result_subscriber import ResultSubscriber
from .stream_errors import NoWorkerError, ResultTimeout, StreamError
from .stream_result import FrameRejected, StreamResult
from .trajectory import Trajectory
from .vehicle_client import VehicleClient
from .worker_status import list_workers

__all__ = ["FramePublisher", "FrameRejected", "NoWorkerError", "ResultSubscriber", "ResultTimeout", "StreamError",
           "StreamResult", "Trajectory", "VehicleClient", "list_workers"]
