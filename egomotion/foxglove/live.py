"""Foxglove's live WebSocket server with the channels of :mod:`egomotion.foxglove.channels`, so that a vehicle
can be watched live in Foxglove (``egomotion stream --foxglove``, the worker's ``foxglove`` setting,
``egomotion serve --foxglove``).

```python
with LiveServer("127.0.0.1:8765", name="egomotion worker") as server:   # Foxglove: ws://127.0.0.1:8765
    server.log("vehicle-7", PairView(pose=..., stamp_s=..., left=..., inlier_mask=..., depth=...))
```

Each source (a vehicle, or ``""`` for the single vehicle of ``egomotion stream``) gets the channels under its own
prefix (``/vehicle-7/egomotion/pose``), created at its first pair; Foxglove is told of them as they appear. The
images are encoded only while a client subscribes to them. Foxglove's protocol is ``foxglove.websocket.v1``.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from .address import parse_address
from .channels import PairView, RunChannels

if TYPE_CHECKING:
    from ..protocol import ResultMessage


class LiveServer:
    """Foxglove's WebSocket server on ``address`` (``HOST:PORT``; port 0 picks a free one, see :attr:`port`).

    :meth:`log` is called from one thread at a time (the worker's processing thread, the replay's result
    callback). Raises :class:`~egomotion.foxglove.address.FoxgloveAddressError` for a bad address, ``OSError``
    where the port cannot be bound (the message names the address)."""

    def __init__(self, address: str, name: str = "egomotion", ground_truth: bool = False) -> None:
        import foxglove

        host, port = parse_address(address)
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port, context=self._context)
        except RuntimeError as error:  # the SDK's FoxgloveError, e.g. "Failed to bind port"
            raise OSError(f"Foxglove's live server cannot listen on {address}: {error}") from error
        self.host = host
        self.ground_truth = ground_truth
        self._sources: dict[str, RunChannels] = {}

    @property
    def port(self) -> int:
        return self._server.port

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    def channels(self, source: str = "") -> RunChannels:
        """The channels of ``source`` (created on first use): topics under ``/SOURCE``, or unprefixed for ``""``."""
        channels = self._sources.get(source)
        if channels is None:
            channels = RunChannels(self._context, prefix=f"/{source}" if source else "",
                                   ground_truth=self.ground_truth)
            self._sources[source] = channels
        return channels

    def log(self, source: str, pair: PairView) -> None:
        """One pair of ``source`` on its channels."""
        self.channels(source).log(pair)

    def stop(self) -> None:
        """Close the channels and stop the server (idempotent)."""
        for channels in self._sources.values():
            channels.close()
        self._sources.clear()
        self._server.stop()

    def __enter__(self) -> "LiveServer":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def pair_from_result(message: "ResultMessage", left: np.ndarray | None,
                     ground_truth: np.ndarray | None = None) -> PairView | None:
    """What a streamed result shows: its accumulated pose, its maps (as sent), the pair's first left image
    ``left`` (the frame of ``prev_seq``) and the ground-truth pose of its frame; stamped with the frame's capture
    time. None for a result without a pose (skipped, error)."""
    pose = message.accumulated_pose
    if pose is None or message.header.status not in ("ok", "no_estimate"):
        return None
    when = message.header.capture_time
    return PairView(pose=pose, stamp_s=0.0 if when is None else float(when), left=left,
                    inlier_mask=message.inlier_mask, valid_mask=message.valid_mask, depth=message.depth,
                    ground_truth=ground_truth)
