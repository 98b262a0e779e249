"""The windowed refinement over a stream of pairs: the last ``N`` two-frame motions refined together.

:class:`PoseWindow` keeps what the refinement (:mod:`egomotion.geometry.window`) needs of the last ``N`` pairs
of an unbroken chain (flow, disparity, inlier and valid masks, the two-frame pose) and refines them each time a
pair is added: the streaming worker's use, where each answer can update the poses of the pairs before it.
:class:`FinalMotions` turns that into a sequence's motions: a pair's final pose is the refinement of the window
of the ``N`` pairs from it on (fewer at the end of a chain: from it to the end), handed on ``N - 1`` pairs later
(or at the end of the chain).

Every window starts from the two-frame poses (never from an earlier window's result), so a pair's final pose
depends only on the pairs from it on: a sequence split into chunks gives a one-process run's poses as long as
each chunk also estimates the ``N - 1`` pairs after its own (``egomotion.odometry.processes``, the Ray
executor). The
two-frame motions themselves, and so the motion priors that chain them, are those of a run without the window.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..camera import Camera
from ..estimator import Estimator, map_camera
from ..geometry.window import WindowConfig, chain_tracks, refine_window
from ..motion import Motion


@dataclass
class _Pair:
    flow: np.ndarray  # (H, W, 2) float32
    disparity: np.ndarray  # (H, W) float32
    inliers: np.ndarray  # (H, W) bool
    valid: np.ndarray | None
    pose: np.ndarray  # (4, 4) the two-frame T(k -> k+1)


def _at_size(mask: np.ndarray | None, camera: Camera) -> np.ndarray | None:
    """``mask`` at ``camera``'s (smaller) size, undoing the estimator's enlargement of it exactly: OpenCV's nearest
    neighbour gives enlarged pixel x the value of floor(x * small / large), so small pixel x' is at large pixel
    ceil(x' * large / small)."""
    if mask is None or (mask.shape[1], mask.shape[0]) == camera.size:
        return mask
    rows = np.ceil(np.arange(camera.height) * mask.shape[0] / camera.height).astype(np.intp)
    cols = np.ceil(np.arange(camera.width) * mask.shape[1] / camera.width).astype(np.intp)
    return mask[np.ix_(np.minimum(rows, mask.shape[0] - 1), np.minimum(cols, mask.shape[1] - 1))]


class PoseWindow:
    """The last ``pairs`` pairs of a chain of ok motions, refined together each time one is added."""

    def __init__(self, pairs: int, config: WindowConfig | None = None) -> None:
        if pairs < 2:
            raise ValueError(f"a window needs at least 2 pairs, got {pairs}")
        self.pairs = pairs
        self.config = config or WindowConfig()
        self._window: deque[_Pair] = deque(maxlen=pairs)
        self._camera: Camera | None = None

    def __len__(self) -> int:
        return len(self._window)

    def two_frame_pose(self, position: int) -> np.ndarray:
        """The two-frame ``T(k -> k+1)`` of the window's pair at ``position`` (0: the oldest)."""
        return self._window[position].pose

    @property
    def camera(self) -> Camera | None:
        """The camera of the pairs held, at their maps' size (None when empty)."""
        return self._camera

    def clear(self) -> None:
        """Break the chain: the next pair starts a new window."""
        self._window.clear()
        self._camera = None

    def push(self, flow: np.ndarray, disparity: np.ndarray, motion: Motion, camera: Camera
             ) -> tuple[np.ndarray | None, float]:
        """Add the pair (its front end's ``flow`` (H, W, 2) and ``disparity`` (H, W), at the processing size or the
        front end's working size, its two-frame ``motion``, ``camera`` at the processing size) and refine the window. Returns the refined ``T(k -> k+1)`` of the
        window's pairs, oldest first and this one last (None: nothing refined, the two-frame poses stand: a
        window of one pair, a failed refinement, or a motion that is no estimate, which also breaks the chain),
        and the time it took in ms."""
        started = time.perf_counter()
        if not motion.ok or motion.inlier_mask is None:
            self.clear()
            return None, 0.0
        # the front end may make its maps at a working size below the processing size (the geometry then ran there,
        # and the estimator brought the motion's masks up to the processing size): the window works at the maps' size
        camera = map_camera(camera, disparity)
        inliers, valid = _at_size(motion.inlier_mask, camera), _at_size(motion.valid_mask, camera)
        if camera != self._camera:
            self.clear()
        self._camera = camera
        self._window.append(_Pair(flow, disparity, inliers, valid, motion.pose))
        return self.refine_from(0), (time.perf_counter() - started) * 1e3

    def refine_from(self, position: int) -> np.ndarray | None:
        """The refined ``T(k -> k+1)`` of the window's pairs from ``position`` on (0: the oldest), refined together
        from their two-frame poses; None when that leaves fewer than 2 pairs or the refinement failed."""
        pairs = list(self._window)[position:]
        if len(pairs) < 2 or self._camera is None:
            return None
        tracks = chain_tracks([p.flow for p in pairs], [p.disparity for p in pairs], [p.inliers for p in pairs],
                              [p.valid for p in pairs], self.config)
        result = refine_window(tracks, np.stack([p.pose for p in pairs]), self._camera, self.config)
        return result.relative if result.ok else None


class FinalMotions:
    """A sequence's motions through a :class:`PoseWindow`: ``emit`` gets each motion, in order, once final."""

    def __init__(self, window: PoseWindow, emit: Callable[[Motion], None]) -> None:
        self.window = window
        self.emit = emit
        self._pending: deque[Motion] = deque()

    def add(self, motion: Motion, flow: np.ndarray | None = None, disparity: np.ndarray | None = None,
            camera: Camera | None = None) -> None:
        """The next pair's two-frame ``motion`` with its front end's maps (None for a pair that was not
        estimated, a skipped frame: it breaks the chain, as a motion that is no estimate or another camera does)."""
        if flow is None or disparity is None or camera is None or not motion.ok:
            self.flush()
            self.emit(motion)
            return
        if self.window.camera is not None and map_camera(camera, disparity) != self.window.camera:
            self.flush()  # another camera: the chain ends
        refined, took_ms = self.window.push(flow, disparity, motion, camera)
        self._pending.append(replace(motion, timings_ms={**motion.timings_ms, "window": took_ms}))
        if len(self._pending) == self.window.pairs:  # the window from the oldest held pair is whole: its final pose
            self._final(0, refined)

    def _final(self, position: int, refined: np.ndarray | None) -> None:
        """Hand on the oldest motion held, the window's pair at ``position``, with the first pose of ``refined``
        (the refinement of the window's pairs from it on; None: failed, the two-frame pose stands)."""
        motion = self._pending.popleft()
        pose = self.window.two_frame_pose(position) if refined is None else refined[0]
        self.emit(replace(motion, pose=pose))

    def flush(self) -> None:
        """The end of the chain: every motion still held is final, each with the refinement of the window's pairs
        from it to the end (a pair's pose depends on the pairs from it on only, at a chain's end too)."""
        while self._pending:
            position = len(self.window) - len(self._pending)
            self._final(position, self.window.refine_from(position))
        self.window.clear()


def window_pairs(estimator: Estimator) -> int:
    """How many pairs ``estimator``'s windowed refinement refines together (``config.window``); 0 when it is off
    (also for ``linear_only``, whose motions are not refined at all, and for estimators without that setting)."""
    config = getattr(estimator, "config", None)
    window = getattr(config, "window", 0)
    return window if window > 1 and not config.linear_only else 0


def new_pose_window(estimator: Estimator) -> PoseWindow | None:
    """A new :class:`PoseWindow` for one chain of ``estimator``'s pairs, or None when its window is off."""
    pairs = window_pairs(estimator)
    return PoseWindow(pairs, estimator.config.window_config) if pairs else None
