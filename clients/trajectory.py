"""Absolute poses rebuilt from streamed results."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .stream_result import StreamResult


@dataclass
class Trajectory:
    """Absolute poses (frame 0's camera = identity) from streamed results.

    A result with a motion chains ``pose[prev_seq] @ T(prev_seq -> seq)`` (the same product as
    ``egomotion.poses.accumulate``); a frame without one (reset, skipped, error, never answered) holds the
    last known pose, as ``egomotion run`` does with an identity for a frame pair without an estimate. A pair that a
    later result's ``refined_poses`` refined (a worker with the windowed refinement on) uses its latest refined pose
    instead of its answer's, as ``egomotion run``'s trajectory uses the refined poses.
    """

    results: dict[int, StreamResult] = field(default_factory=dict)
    # (prev_seq, seq) -> (seq of the result that carried it, pose): the latest refinement of each pair
    refined: dict[tuple[int, int], tuple[int, np.ndarray]] = field(default_factory=dict)

    def add(self, result: StreamResult) -> None:
        if result.seq is not None and result.seq not in self.results:  # the first answer wins
            self.results[result.seq] = result
            for prev_seq, seq, pose in result.refined_poses:  # a later answer's refinement supersedes, in any order
                if (prev_seq, seq) not in self.refined or self.refined[(prev_seq, seq)][0] < result.seq:
                    self.refined[(prev_seq, seq)] = (result.seq, pose)

    def poses(self, count: int) -> np.ndarray:
        """``count`` poses, for seqs ``0 .. count-1``."""
        absolute: list[np.ndarray] = []
        for seq in range(count):
            result = self.results.get(seq)
            previous = absolute[-1] if absolute else np.eye(4)
            if seq == 0:
                absolute.append(np.eye(4))
            elif result is not None and result.pose is not None and result.header.prev_seq is not None \
                    and result.header.prev_seq < seq:
                pose = self.refined.get((result.header.prev_seq, seq), (seq, result.pose))[1]
                absolute.append(absolute[result.header.prev_seq] @ pose)
            else:
                absolute.append(previous)
        return np.stack(absolute)
