"""The sequence layer: what connects a sequence's frame pairs, above the one-pair :class:`egomotion.estimator.
Estimator`.

- :class:`SequenceOdometry` (``sequence``): one sequence's state and the only place its rules are written (the
  held frame and its prepared work, the motion prior and its chain restarts, the restart fallback, the window);
- ``chain``: where the chain of priors restarts (the cuts of a split run);
- ``warm_start``: where a split run's part must begin to give one process's motions;
- ``window``: the windowed refinement of a chain's last pairs;
- ``single``, ``processes``, ``estimate``: a whole sequence's motions on one process or several.

``egomotion run``, the service's runners (local and Ray) and the streaming worker drive it.
"""
from .chain import prior_chain_starts, starts_prior_chain
from .estimate import estimate_sequence
from .processes import default_processes, usable_processes
from .sequence import HeldFrame, SequenceOdometry
from .single import Cancelled, ProgressCallback
from .warm_start import warm_start_position
from .window import FinalMotions, PoseWindow, window_pairs

__all__ = [
    "Cancelled", "FinalMotions", "HeldFrame", "PoseWindow", "ProgressCallback", "SequenceOdometry",
    "default_processes", "estimate_sequence", "prior_chain_starts", "starts_prior_chain", "usable_processes",
    "warm_start_position", "window_pairs",
]
