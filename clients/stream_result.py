"""One result as the streaming SDK delivers it (``StreamResult``), and the error an error result raises."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egomotion.protocol import DROP_STATUSES, Adaptation, ResultHeader, ResultMessage

from .stream_errors import StreamError


@dataclass
class StreamResult:
    """One result as the client received it: the decoded message plus client-side timing."""

    message: ResultMessage
    key: str
    received_time: float  # client clock, UNIX seconds
    latency_s: float | None = None  # end-to-end: handed to the SDK -> result received (same client only)

    @property
    def header(self) -> ResultHeader:
        return self.message.header

    @property
    def vehicle_id(self) -> str:
        return self.message.header.vehicle_id

    @property
    def seq(self) -> int | None:
        return self.message.header.seq

    @property
    def status(self) -> str:
        return self.message.header.status

    @property
    def ok(self) -> bool:
        return self.message.ok

    @property
    def dropped(self) -> bool:
        """The worker's overload policy answered this frame without estimating it (``stale``, ``overloaded``,
        ``refused``: docs/protocol.md, "Drop answers")."""
        return self.status in DROP_STATUSES

    @property
    def late_ms(self) -> float | None:
        """For a ``stale`` answer: how long the frame had waited at the worker when it was dropped (ms)."""
        return self.message.header.late_ms

    @property
    def reason(self) -> str | None:
        return self.message.header.reason

    @property
    def reset(self) -> bool:
        return self.message.header.reset

    @property
    def pose(self) -> np.ndarray | None:
        return self.message.pose

    @property
    def accumulated_pose(self) -> np.ndarray | None:
        return self.message.accumulated_pose

    @property
    def refined_poses(self) -> list[tuple[int, int, np.ndarray]]:
        """``(prev_seq, seq, T(prev_seq -> seq))`` of earlier pairs as the worker's windowed refinement now has
        them, each replacing that pair's earlier pose (empty unless the worker refines: its ``window`` setting;
        :class:`Trajectory` applies them)."""
        return self.message.refined_poses

    @property
    def adaptation(self) -> Adaptation | None:
        """The vehicle's adaptation round that ended before this answer, from a worker that adapts the vehicles'
        models (``adapt_vehicles``): ``outcome`` swapped (this answer's ``model_id`` is the new weights'), kept or
        failed, with the held-back photometric loss before and after (None on every other answer)."""
        return self.message.header.adaptation

    @property
    def inlier_mask(self) -> np.ndarray | None:
        return self.message.inlier_mask

    @property
    def valid_mask(self) -> np.ndarray | None:
        """The pixels the geometry judged (None unless the worker sends them: ``send_valid_mask``)."""
        return self.message.valid_mask

    @property
    def depth(self) -> np.ndarray | None:
        return self.message.depth

    def raise_for_error(self) -> "StreamResult":
        """Raise ``FrameRejected`` if this is an error result; return self otherwise."""
        if self.status == "error":
            raise FrameRejected(self)
        return self


class FrameRejected(StreamError):
    """The worker answered a frame with an error result (``code`` is the protocol error code)."""

    def __init__(self, result: "StreamResult") -> None:
        super().__init__(f"vehicle {result.vehicle_id!r} frame {result.seq}: {result.header.error_code}: "
                         f"{result.header.reason}")
        self.result = result
        self.code = result.header.error_code
