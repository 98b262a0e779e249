"""Per-vehicle state of a worker: the pairing protocol of its stream, its calibrations and the accumulated pose.

The rules (docs/streaming.md, "Pairing"): a frame is paired with the previous *processed* frame of the vehicle.
Skipped and rejected frames keep the sequence continuous (they were seen), so pairing goes across them. The pairing
restarts (``reset``) at the first frame of a stream, after a sequence gap (frames never seen), when the sequence goes
backwards (vehicle restarted), when the calibration changes, when this worker has just taken the vehicle over, and
after the estimator failed on the previous frame. What connects one pair to the next (the held frame and its
prepared work, the motion prior, the window) is the sequence layer's (:class:`egomotion.odometry.SequenceOdometry`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from egomotion.camera import Camera
from egomotion.estimator import Estimator, PreparedFrame
from egomotion.motion import Motion
from egomotion.odometry import HeldFrame, SequenceOdometry

from .adaptation import VehicleAdaptation
from .reorder import Reorder


@dataclass
class VehicleState:
    """What one worker remembers about one vehicle it serves."""

    vehicle_id: str
    odometry: SequenceOdometry  # the vehicle's sequence: held frame, guides, window
    acquired: str = "appeared"  # "appeared" or "reassigned: ..." (why this worker serves it; reported at reset)
    last_seq: int | None = None  # last sequence number seen with a readable header
    camera_refs: dict[str, Camera] = field(default_factory=dict)
    accumulated: np.ndarray = field(default_factory=lambda: np.eye(4))
    origin_seq: int | None = None
    pending_reset: str | None = None
    # Received frames back in sequence order (duplicates dropped, a frame after a hole held a moment): reorder.py
    order: Reorder = field(default_factory=lambda: Reorder(window=64, wait_s=0.05))
    adaptation: VehicleAdaptation | None = None  # its recent frames and own weights (adapt_vehicles), else None

    @property
    def estimator(self) -> Estimator:
        """The estimator of the vehicle's pairs: the worker's, or the vehicle's own after an adaptation swap."""
        return self.odometry.estimator

    @property
    def previous(self) -> HeldFrame | None:
        """The last processed frame, which the next frame pairs with (None: the next frame resets)."""
        return self.odometry.previous

    def observe(self, seq: int) -> None:
        """Note a frame's sequence number (processed, skipped or rejected); a discontinuity forces a reset."""
        if self.last_seq is not None and seq != self.last_seq + 1 and self.pending_reset is None:
            if seq <= self.last_seq:
                self.pending_reset = f"sequence restarted: seq {seq} after {self.last_seq}"
            else:
                missing = seq - self.last_seq - 1
                self.pending_reset = f"gap: expected seq {self.last_seq + 1}, got {seq} ({missing} frame(s) missing)"
        self.last_seq = seq

    def reset_reason(self, seq: int, camera: Camera) -> str | None:
        """Why frame ``seq`` cannot be paired with the previous processed frame, or ``None`` if it can.

        Call after ``observe(seq)``.
        """
        if self.pending_reset is not None:
            return self.pending_reset
        previous = self.previous
        if previous is None:
            if self.origin_seq is None and seq == 0:
                return "start: first frame of the stream"
            if self.origin_seq is None and self.acquired.startswith("reassigned"):
                return f"new owner: first frame this worker receives for the vehicle ({self.acquired})"
            if self.origin_seq is None:
                return f"start: first frame received from the vehicle (seq {seq})"
            return "no previous usable frame"
        if camera != previous.camera:
            return "calibration changed"
        return None

    def start_chain(self, seq: int, left: np.ndarray, right: np.ndarray | None, camera: Camera) -> None:
        """This frame becomes the origin of a new accumulated pose and of a new sequence."""
        self.odometry.begin(seq, left, right, camera)
        self.accumulated = np.eye(4)
        self.origin_seq = seq
        self.pending_reset = None

    def advance(self, seq: int, left: np.ndarray, right: np.ndarray | None, camera: Camera, motion: Motion,
                prepared: PreparedFrame | None = None) -> None:
        """Chain the pair's ``motion`` (``T(previous -> seq)``) onto the accumulated pose (same product as
        ``egomotion.poses.accumulate``); this frame is the next one's partner (``prepared``: its work done
        already, see ``SequenceOdometry.advance``)."""
        self.accumulated = self.accumulated @ np.asarray(motion.pose, dtype=np.float64)
        self.odometry.advance(seq, left, right, camera, motion, prepared)
        self.pending_reset = None

    def use_estimator(self, estimator: Estimator) -> None:
        """The vehicle's next pairs are estimated by ``estimator`` (new weights): the held frame stays the next
        pair's start (its work done ahead is redone with them) and the chain of motion priors breaks there, as
        at a skipped frame; the pairing and the accumulated pose go on."""
        held = self.previous
        self.odometry = SequenceOdometry(estimator)
        if held is not None:
            self.odometry.begin(held.index, held.left, held.right, held.camera)

    def fail(self, reason: str) -> None:
        """The estimator failed on a frame: the next frame must restart the pairing."""
        self.odometry.forget()
        self.pending_reset = reason
