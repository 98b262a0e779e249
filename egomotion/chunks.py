"""Contiguous chunks of a sequence's frames, for running its frame pairs in parallel: the local processes
of ``egomotion.odometry.processes`` and the Ray actors of the batch service share this plan."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence


@dataclass(frozen=True)
class Chunk:
    """Frames ``start .. stop-1`` (positions in the sequence); pairs ``start .. stop-2``."""

    start: int
    stop: int


def plan_chunks(num_frames: int, chunk_frames: int, overlap: int) -> list[Chunk]:
    """Chunks of ``chunk_frames`` frames, neighbours sharing ``overlap`` frames (the last may be shorter)."""
    if num_frames < 2:
        raise ValueError(f"a sequence needs at least 2 frames, got {num_frames}")
    if not 1 <= overlap < chunk_frames - 1:
        raise ValueError(f"overlap must be in 1..chunk_frames-2, got overlap {overlap}, chunk {chunk_frames}")
    chunks, start = [], 0
    while True:
        stop = min(start + chunk_frames, num_frames)
        chunks.append(Chunk(start, stop))
        if stop == num_frames:
            return chunks
        start = stop - overlap


def _inner_cuts(num_frames: int, cuts: Sequence[int]) -> list[int]:
    """The cut positions strictly inside a sequence of ``num_frames`` frames (at least 2), sorted, each once."""
    if num_frames < 2:
        raise ValueError(f"a sequence needs at least 2 frames, got {num_frames}")
    return sorted({c for c in cuts if 0 < c < num_frames - 1})


def plan_split(num_frames: int, parts: int, cuts: Sequence[int]) -> list[Chunk]:
    """At most ``parts`` chunks of nearly equal length sharing their boundary frame, each boundary one of ``cuts``
    (frame positions): the one nearest to each even split point. Fewer chunks when cuts are too sparse."""
    inner = _inner_cuts(num_frames, cuts)
    bounds = [0]
    for k in range(1, parts):
        ideal = k * (num_frames - 1) / parts
        later = [c for c in inner if c > bounds[-1]]
        if not later:
            break
        bounds.append(min(later, key=lambda c: abs(c - ideal)))
    bounds.append(num_frames - 1)
    return [Chunk(a, b + 1) for a, b in zip(bounds, bounds[1:])]


def plan_chunks_at(num_frames: int, chunk_frames: int, overlap: int, cuts: Sequence[int]) -> list[Chunk]:
    """Chunks of at most about ``chunk_frames`` frames that start only at ``cuts`` (frame positions; the first at 0),
    each reaching ``overlap`` frames past the next one's start (where a chain of motion priors restarts, a chunk
    can start without losing a guide; its pairs before the next start are its own: ``pair_owners(..., at_start)``)."""
    allowed = _inner_cuts(num_frames, cuts)
    if overlap < 1 or chunk_frames - overlap < 1:
        raise ValueError(f"need 1 <= overlap < chunk_frames, got overlap {overlap}, chunk {chunk_frames}")
    starts = [0]
    while True:
        later = [c for c in allowed if c > starts[-1]]
        if not later:
            break
        within = [c for c in later if c <= starts[-1] + chunk_frames - overlap]
        starts.append(within[-1] if within else later[0])
    stops = [min(num_frames, following + overlap) for following in starts[1:]] + [num_frames]
    return [Chunk(a, b) for a, b in zip(starts, stops)]


def pair_owners(chunks: Sequence[Chunk], at_start: bool = False) -> list[int]:
    """For each frame pair, the chunk whose motion the stitched trajectory uses: split mid-overlap, or
    (``at_start``) where the next chunk starts."""
    def split(k: int) -> int:  # first pair chunk k+1 owns: the middle of the overlap of chunks k and k+1
        if at_start:
            return chunks[k + 1].start
        return chunks[k + 1].start + (chunks[k].stop - chunks[k + 1].start) // 2

    owners = []
    for k, chunk in enumerate(chunks):
        first = chunk.start if k == 0 else split(k - 1)
        end = chunk.stop - 1 if k == len(chunks) - 1 else split(k)  # exclusive
        owners.extend([k] * (end - first))
    return owners
