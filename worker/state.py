"""Per-vehicle state of a worker: the previous frame, the calibration and the accumulated pose.

The rules (docs/streaming.md, "Pairing"): a frame is paired with the previous *processed* frame of the vehicle.
Skipped and rejected frames keep the sequence continuous (they were seen), so pairing goes across them. The pairing
restarts (``reset``) at the first frame of a stream, after a sequence gap (frames never seen), when the sequence goes
backwards (vehicle restarted), when the calibration changes, when this worker has just taken the vehicle over, and
after the estimator failed on the previous frame.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from egomotion.camera import Camera

from .reorder import Reorder


@dataclass
class PreviousFrame:
    seq: int
    left: np.ndarray
    right: np.ndarray
    camera: Camera
    prepared: Any = None  # Estimator.prepare() of this frame, done while waiting for the next one
    # The pose estimated for the pair that ended at this frame and how many frames it spanned: the next pair's
    # motion prior (Estimator.motion_prior) when it spans as many (skipped frames change the motion to guess).
    arrived_by: np.ndarray | None = None
    arrival_span: int = 0

    def prior_source(self, seq: int) -> np.ndarray | None:
        """The pose to guess the pair (this frame, ``seq``) from, or None."""
        return self.arrived_by if self.arrived_by is not None and seq - self.seq == self.arrival_span else None


@dataclass
class VehicleState:
    """What one worker remembers about one vehicle it serves."""

    vehicle_id: str
    acquired: str = "appeared"  # "appeared" or "reassigned: ..." (why this worker serves it; reported at reset)
    last_seq: int | None = None  # last sequence number seen with a readable header
    previous: PreviousFrame | None = None
    camera_refs: dict[str, Camera] = field(default_factory=dict)
    accumulated: np.ndarray = field(default_factory=lambda: np.eye(4))
    origin_seq: int | None = None
    pending_reset: str | None = None
    # Received frames back in sequence order (duplicates dropped, a frame after a hole held a moment): reorder.py
    order: Reorder = field(default_factory=lambda: Reorder(window=64, wait_s=0.05))
    # The windowed refinement of this chain (egomotion.windowed.PoseWindow, None: off), the (prev_seq, seq) of
    # the pairs it holds, oldest first, and what its last refinement changed, for the next answer (take_refined)
    window: Any = None
    window_pairs: deque = field(default_factory=deque)
    refined: list = field(default_factory=list)

    def refine(self, prev_seq: int, seq: int, flow: np.ndarray, disparity: np.ndarray, motion: Any,
               camera: Camera) -> None:
        """Add the pair (``prev_seq``, ``seq``) (its front end's maps and two-frame ``motion``) to the window and
        refine it; ``take_refined`` then gives the ``(prev_seq, seq, T(prev_seq -> seq))`` of the window's pairs as
        refined (nothing when the window is off, holds one pair, or the motion is no estimate, which breaks the
        chain)."""
        if self.window is None:
            return
        refined, _ = self.window.push(flow, disparity, motion, camera)
        if not len(self.window):
            self.window_pairs.clear()
            return
        self.window_pairs.append((prev_seq, seq))
        while len(self.window_pairs) > len(self.window):
            self.window_pairs.popleft()
        if refined is not None:
            self.refined = [(a, b, pose) for (a, b), pose in zip(self.window_pairs, refined)]

    def take_refined(self) -> list[tuple[int, int, np.ndarray]]:
        """The pairs the last ``refine`` changed, once: the next answer carries them."""
        refined, self.refined = self.refined, []
        return refined

    def _break_window(self) -> None:
        if self.window is not None:
            self.window.clear()
        self.window_pairs.clear()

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
        if self.previous is None:
            if self.origin_seq is None and seq == 0:
                return "start: first frame of the stream"
            if self.origin_seq is None and self.acquired.startswith("reassigned"):
                return f"new owner: first frame this worker receives for the vehicle ({self.acquired})"
            if self.origin_seq is None:
                return f"start: first frame received from the vehicle (seq {seq})"
            return "no previous usable frame"
        if camera != self.previous.camera:
            return "calibration changed"
        return None

    def start_chain(self, seq: int, left: np.ndarray, right: np.ndarray, camera: Camera) -> None:
        """This frame becomes the origin of a new accumulated pose."""
        self.previous = PreviousFrame(seq, left, right, camera)
        self.accumulated = np.eye(4)
        self.origin_seq = seq
        self.pending_reset = None
        self._break_window()

    def advance(self, seq: int, left: np.ndarray, right: np.ndarray, camera: Camera, pose: np.ndarray,
                estimated: bool = True) -> None:
        """Chain ``T(previous -> seq)`` onto the accumulated pose (same product as ``egomotion.poses.accumulate``);
        an ``estimated`` pose (not a no-estimate's identity) is the next pair's prior source."""
        self.accumulated = self.accumulated @ np.asarray(pose, dtype=np.float64)
        span = seq - self.previous.seq if self.previous is not None else 0
        self.previous = PreviousFrame(seq, left, right, camera, arrived_by=np.array(pose, dtype=np.float64)
                                      if estimated else None, arrival_span=span)
        self.pending_reset = None

    def fail(self, reason: str) -> None:
        """The estimator failed on a frame: the next frame must restart the pairing."""
        self.previous = None
        self.pending_reset = reason
        self._break_window()
