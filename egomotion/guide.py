"""The guide of one frame pair: what the estimator's front end may take as a guess of the pair's motion.

A sequence decides which guide each pair gets (:mod:`egomotion.odometry`); the estimator only takes one
(:meth:`egomotion.estimator.Estimator.measure`). Both apply the rule of this module on what may guide at all.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .motion import Motion

# A guess beyond these is no guess worth warping by (KITTI's fastest frames: ~3 m and ~0.1 rad).
MAX_PRIOR_TRANSLATION_M = 10.0
MAX_PRIOR_ROTATION_RAD = 0.5
# A motion judged on almost no pixels (the flow failed nearly everywhere, e.g. DIS lost a sharp turn) guides no
# pair: its pose is a guess from a few scattered pixels, and warping the next pair by it only carries the error on.
MIN_PRIOR_JUDGED_FRACTION = 0.02


@dataclass(frozen=True, eq=False)  # arrays have no single truth value to compare by
class PairGuide:
    """The guesses a pair's front end may be guided by, each a 4x4 ``T(t->t+1)`` or None.

    ``prior``: the motion prior, the previous pair's motion inside a chain of priors; the front end's flow then
    starts from the flow that motion predicts. ``restart_fallback``: at a chain's restart, where the pair has no
    prior, the previous motion to fall back on when the pair's own sparse estimate finds no pose (unguided, a
    lead vehicle's small flow can outweigh the world's). A guide with neither leaves the pair to its own sparse
    estimate (estimators with sparse guides) or unguided."""

    prior: np.ndarray | None = None
    restart_fallback: np.ndarray | None = None

    @property
    def empty(self) -> bool:
        """Neither a prior nor a fallback: the pair is on its own."""
        return self.prior is None and self.restart_fallback is None


UNGUIDED = PairGuide()


def may_guide(motion: Motion) -> bool:
    """Whether ``motion`` may guide another pair: an estimate judged on at least ``MIN_PRIOR_JUDGED_FRACTION`` of
    the image (where that is known)."""
    fraction = motion.judged_fraction
    return motion.ok and (fraction is None or fraction >= MIN_PRIOR_JUDGED_FRACTION)


def guiding_pose(source: Motion | np.ndarray | None) -> np.ndarray | None:
    """``source``'s pose (a Motion, or a 4x4 pose) if it may guide a pair, else None: a Motion must pass
    :func:`may_guide`; the pose must be finite and plausible (at most ``MAX_PRIOR_TRANSLATION_M`` and
    ``MAX_PRIOR_ROTATION_RAD`` a frame: a bad guess would only mislead the flow)."""
    if source is None:
        return None
    if isinstance(source, Motion):
        if not may_guide(source):
            return None
        source = source.pose
    pose = np.asarray(source, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        return None
    cos_angle = (np.trace(pose[:3, :3]) - 1.0) / 2.0
    if np.linalg.norm(pose[:3, 3]) > MAX_PRIOR_TRANSLATION_M or cos_angle < np.cos(MAX_PRIOR_ROTATION_RAD):
        return None
    return pose
