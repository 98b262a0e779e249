"""A sequence's motions: every consecutive frame pair estimated, on one process or several."""
from __future__ import annotations

from typing import Callable

from ..data.sequence import StereoSequence
from ..estimator import Estimator
from ..motion import Motion
from .processes import estimate_in_processes, usable_processes
from .single import ProgressCallback, estimate_in_one_process


def estimate_sequence(
    sequence: StereoSequence,
    estimator: Estimator,
    progress: ProgressCallback | None = None,
    should_cancel: Callable[[], bool] | None = None,
    overlap: bool = True,
    processes: int = 1,
    read_ahead: bool = True,
    keep_maps: Callable[[int], bool] | None = None,
    progress_maps: bool = True,
) -> list[Motion]:
    """One Motion per consecutive frame pair; each image is decoded once.

    Each pair is guided as :class:`egomotion.odometry.SequenceOdometry` rules: by the motion of the pair before it
    (its prior) where the estimator takes one, except where the chain restarts (the first pair, after a skipped
    frame, and every ``config.motion_prior_block`` frames by frame index), where that motion is only the fallback of
    the pair's sparse guide. With the windowed refinement on, each motion's pose is the refinement of the window of
    pairs from it on, and ``progress`` sees it once final, the window's size - 1 pairs later; the priors are the
    two-frame motions, as without it. The two-frame motions are exactly those of calling ``estimator.step`` pair
    by pair with those guides. An error in any pair is raised in sequence order; with ``sequence.skip_unreadable``
    an unreadable frame is bridged over (docs/architecture.md, "Unreadable frames").

    ``progress(done, total, motion)`` sees each motion, in order within a process. ``should_cancel`` is polled
    between pairs; True raises :class:`Cancelled`. ``keep_maps(position)``: whether the motion at that position
    keeps its per-pixel maps once ``progress`` has seen it (else :meth:`Motion.without_maps`, which bounds a long
    run's memory); None keeps them all. ``progress_maps=False``: ``progress`` does not need the maps where
    ``keep_maps`` drops them, so the processes that share the pairs do not send them (~3 MB a pair at native size).
    ``overlap``, ``read_ahead``: see :func:`estimate_in_one_process`.

    ``processes`` > 1: the pairs are split over that many forked processes (:mod:`egomotion.odometry.processes`;
    a fork-safe front end on Linux only, else one process), which give the same motions."""
    count = usable_processes(estimator, processes, len(sequence) - 1)
    if count > 1:
        return estimate_in_processes(sequence, estimator, count, progress, should_cancel, keep_maps,
                                     send_maps=None if progress_maps else keep_maps)
    return estimate_in_one_process(sequence, estimator, progress, should_cancel, overlap, read_ahead, keep_maps)
