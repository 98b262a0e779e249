"""Where a sequence's chain of motion priors restarts.

Each pair is guided by the motion of the pair before it (the motion prior), except where the chain restarts: at
every pair whose first frame's index (frame index or sequence number) is a multiple of
``EstimatorConfig.motion_prior_block``. Those are the places a sequence may be cut into chunks (processes, Ray
actors) without any pair losing its prior, so that a split run gives one process's motions.
"""
from __future__ import annotations

from typing import Sequence

from ..estimator import EstimatorConfig

DEFAULT_BLOCK = EstimatorConfig.motion_prior_block


def starts_prior_chain(index: int, block: int = DEFAULT_BLOCK) -> bool:
    """Whether the pair starting at frame ``index`` begins a new chain of motion priors, i.e. gets no prior."""
    return index % block == 0


def prior_chain_starts(frame_indices: Sequence[int], block: int = DEFAULT_BLOCK) -> list[int]:
    """Positions in ``frame_indices`` where the chain of motion priors restarts: the cuts for splitting a
    sequence into chunks that give one process's motions."""
    return [position for position, index in enumerate(frame_indices) if starts_prior_chain(index, block)]
