"""Where a part of a sequence must begin for its motions to be one process's: the warm start of a split run."""
from __future__ import annotations

from ..data.sequence import StereoSequence
from ..estimator import Estimator
from ..images import ImageError
from .chain import prior_chain_starts


def warm_start_position(sequence: StereoSequence, estimator: Estimator, position: int) -> int:
    """Where a run of ``sequence``'s pairs must begin for those from ``position`` (a restart of the chain of motion
    priors: a chunk's start) to be one process's motions. ``position`` itself, unless its pair finds no guide of its
    own (:meth:`Estimator.guides_itself`) and so, in one process, is guided by the previous motion (the guide's
    ``restart_fallback``); then the restart before it, and so on back to one that guides itself or to the first
    frame. Costs one sparse estimate a restart it looks at, and the run then estimates the pairs before
    ``position`` again."""
    if not getattr(estimator, "uses_motion_prior", False):
        return position
    restarts = [p for p in prior_chain_starts(sequence.frame_indices, estimator.config.motion_prior_block)
                if 0 < p <= position and p + 1 < len(sequence)]
    for candidate in reversed(restarts):
        try:
            start, following = sequence.frame(candidate), sequence.frame(candidate + 1, right=False)
        except ImageError:  # no pair there: a skipped frame restarts the chain without a fallback anyway
            return candidate
        if estimator.guides_itself(start.left, start.right, following.left, sequence.camera):
            return candidate
    return 0
