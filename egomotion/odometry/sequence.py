"""One sequence's state between its pairs, and the only place the rules that connect pairs are written.

A sequence is a batch run's frames or one vehicle's stream. :class:`SequenceOdometry` holds what a pair needs of
the pairs before it:

- the frame the next pair starts from, with the work done ahead on it (:meth:`Estimator.prepare`);
- the motion of the last pair, which guides the next one (:meth:`guide`): as its motion prior inside a chain of
  priors, only as the fallback of its sparse guide where the chain restarts (:mod:`egomotion.odometry.chain`),
  and not at all where the pairs span different numbers of frames (after a skipped frame the bridging pair's
  motion covers two frames and is no guess for one) or the chain was broken;
- the windowed refinement of the chain's last pairs (:mod:`egomotion.odometry.window`).

``egomotion run`` (:func:`egomotion.odometry.estimate_sequence`), its processes, the Ray actors and the streaming
worker drive it; the estimator itself does one pair and keeps none of this.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..camera import Camera
from ..estimator import Estimator, Measurement, PreparedFrame
from ..guide import UNGUIDED, PairGuide, guiding_pose
from ..images import ImageError
from ..motion import Motion
from .chain import DEFAULT_BLOCK, starts_prior_chain
from .window import FinalMotions, new_pose_window


@dataclass
class HeldFrame:
    """The frame the sequence's next pair starts from (``index``: frame index or sequence number)."""

    index: int
    left: np.ndarray
    right: np.ndarray | None
    camera: Camera
    prepared: PreparedFrame | None = None  # Estimator.prepare() of this frame, done before the next one came


@dataclass(frozen=True)
class _Arrival:
    """The last pair recorded: its frame indices and the pose it may guide the next pair by (None: none)."""

    start: int
    end: int
    guiding_pose: np.ndarray | None


class SequenceOdometry:
    """The state one sequence carries from pair to pair (see the module doc). Not thread-safe: one driver."""

    def __init__(self, estimator: Estimator) -> None:
        self.estimator = estimator
        # duck-typed estimators (the OpenCV peer) take no guide
        self.uses_guides = bool(getattr(estimator, "uses_motion_prior", False))
        self.block = estimator.config.motion_prior_block if self.uses_guides else DEFAULT_BLOCK
        self.previous: HeldFrame | None = None
        self._arrival: _Arrival | None = None
        self._window = new_pose_window(estimator)
        self._window_pairs: deque[tuple[int, int]] = deque()
        self._refined: list[tuple[int, int, np.ndarray]] = []

    def guide(self, start: int, end: int) -> PairGuide:
        """The guide of the pair from frame ``start`` to frame ``end``: from the last recorded pair if it ended at
        ``start`` and spanned as many frames, its motion may guide (:func:`egomotion.guide.guiding_pose`) and the
        estimator takes guides; the prior inside a chain, the restart fallback where the chain restarts."""
        arrival = self._arrival
        if (not self.uses_guides or arrival is None or arrival.guiding_pose is None or arrival.end != start
                or arrival.end - arrival.start != end - start):
            return UNGUIDED
        if starts_prior_chain(start, self.block):
            return PairGuide(restart_fallback=arrival.guiding_pose)
        return PairGuide(prior=arrival.guiding_pose)

    def record(self, start: int, end: int, motion: Motion | np.ndarray) -> None:
        """The motion of the pair from frame ``start`` to ``end`` (or its 4x4 pose): the next pair's guide source."""
        self._arrival = _Arrival(start, end, guiding_pose(motion) if self.uses_guides else None)

    def break_chain(self) -> None:
        """No pair follows on the last one (a skipped frame, a reset, a failed estimate): the next pair has no
        guide from it, and the window starts anew."""
        self._arrival = None
        if self._window is not None:
            self._window.clear()
        self._window_pairs.clear()

    # the frame the next pair starts from

    def begin(self, index: int, left: np.ndarray, right: np.ndarray | None, camera: Camera) -> None:
        """Start the sequence (again) at this frame: the chain breaks and this frame starts the next pair."""
        self.break_chain()
        self.previous = HeldFrame(index, left, right, camera)

    def prepare_previous(self) -> None:
        """Do the held frame's share of the next pair now (resize, SGBM), while no frame waits; the next
        :meth:`measure` then skips it. Raises what :meth:`Estimator.prepare` raises."""
        held = self.previous
        if held is not None and held.prepared is None:
            held.prepared = self.estimator.prepare(held.left, held.right, held.camera)

    def measure(self, index: int, left: np.ndarray, camera: Camera) -> Measurement:
        """The front end of the pair from the held frame to this one (``index``, its ``left`` image), with the
        pair's guide and the work done ahead on the held frame."""
        held = self.previous
        if held is None:
            raise RuntimeError("no frame is held to pair with: begin() the sequence first")
        return self.estimator.measure(held.left, held.right, left, camera, prepared=held.prepared,
                                      guide=self.guide(held.index, index))

    def prepare_following(self, left: np.ndarray, right: np.ndarray | None, camera: Camera) -> PreparedFrame | None:
        """The frame a pair ends at, prepared for that pair's geometry (``Estimator.solve(..., following)``) where
        the estimator fits the t+1 disparity (``Estimator.uses_following_disparity``), else None; pass it on to
        :meth:`advance`, whose held frame then needs no :meth:`prepare_previous`. None too where the frame cannot
        be prepared (the pair then goes without it; the next pair reports the problem)."""
        if not getattr(self.estimator, "uses_following_disparity", False):
            return None
        try:
            return self.estimator.prepare(left, right, camera)
        except ImageError:
            return None

    def advance(self, index: int, left: np.ndarray, right: np.ndarray | None, camera: Camera,
                motion: Motion, prepared: PreparedFrame | None = None) -> None:
        """The pair from the held frame to this one gave ``motion``: record it and hold this frame (``prepared``:
        its :meth:`prepare_following`, or None)."""
        if self.previous is not None:
            self.record(self.previous.index, index, motion)
        self.previous = HeldFrame(index, left, right, camera, prepared)

    def forget(self) -> None:
        """Hold no frame and break the chain (the estimator failed on the pair, or the frame was rejected): the
        next frame must :meth:`begin` again."""
        self.previous = None
        self.break_chain()

    # the windowed refinement

    @property
    def window_pairs(self) -> int:
        """The pairs the windowed refinement refines together (0: off)."""
        return 0 if self._window is None else self._window.pairs

    def final_motions(self, emit: Callable[[Motion], None]) -> FinalMotions | None:
        """A batch run's motions through the window: ``emit`` sees each once final (None when the window is off,
        then each motion is final at once)."""
        return None if self._window is None else FinalMotions(self._window, emit)

    def refine(self, start: int, end: int, measurement: Measurement, motion: Motion) -> None:
        """Add the pair (``start``, ``end``) (its front end's maps and two-frame ``motion``) to the window and
        refine it; :meth:`take_refined` then gives the ``(start, end, T(start -> end))`` of the window's pairs as
        refined (nothing when the window is off, holds one pair, or the motion is no estimate, which breaks the
        chain). The streaming worker's use: each answer can update the poses of the pairs before it."""
        if self._window is None:
            return
        output = measurement.output
        refined, _ = self._window.push(output.flow, output.disparity, motion, measurement.camera)
        if not len(self._window):
            self._window_pairs.clear()
            return
        self._window_pairs.append((start, end))
        while len(self._window_pairs) > len(self._window):
            self._window_pairs.popleft()
        if refined is not None:
            self._refined = [(a, b, pose) for (a, b), pose in zip(self._window_pairs, refined)]

    def take_refined(self) -> list[tuple[int, int, np.ndarray]]:
        """The pairs the last :meth:`refine` changed, once: the next answer carries them."""
        refined, self._refined = self._refined, []
        return refined
