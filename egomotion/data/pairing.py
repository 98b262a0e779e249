"""Left and right frames paired by their timestamps: pairs where the stamps agree, the rest reported, never
shifted onto a neighbour's partner."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .base import InputError

# more unpaired frames than this share of either side's is no recording to estimate from, but a wrong pair of inputs
UNPAIRED_LIMIT = 0.05


@dataclass(frozen=True)
class Pairing:
    """``pairs`` (left position, right position) in time order; the positions of frames without a partner."""

    pairs: list[tuple[int, int]]
    left_only: list[int]
    right_only: list[int]
    tolerance_ns: int
    summary: str = ""  # the rates, counts and unpaired frames, for a warning

    @property
    def unpaired(self) -> int:
        return len(self.left_only) + len(self.right_only)


def rate_hz(stamps_ns: np.ndarray) -> float:
    """Median frame rate of sorted stamps (0 for fewer than two)."""
    if len(stamps_ns) < 2:
        return 0.0
    period = float(np.median(np.diff(stamps_ns)))
    return 1e9 / period if period > 0 else 0.0


def pair_by_stamp(left_ns: list[int], right_ns: list[int], tolerance_ns: int | None = None) -> Pairing:
    """Pair sorted stamps (ns) that agree within ``tolerance_ns`` (default: a tenth of the shorter median frame
    period, at most 5 ms), each stamp used once."""
    left, right = np.asarray(left_ns, dtype=np.int64), np.asarray(right_ns, dtype=np.int64)
    if tolerance_ns is None:
        periods = [np.median(np.diff(s)) for s in (left, right) if len(s) > 1]
        tolerance_ns = int(min(5e6, 0.1 * min(periods))) if periods else int(5e6)
    pairs, left_only, right_only = [], [], []
    i = j = 0
    while i < len(left) and j < len(right):
        gap = int(left[i]) - int(right[j])
        if abs(gap) <= tolerance_ns:
            pairs.append((i, j))
            i, j = i + 1, j + 1
        elif gap < 0:
            left_only.append(i)
            i += 1
        else:
            right_only.append(j)
            j += 1
    left_only += list(range(i, len(left)))
    right_only += list(range(j, len(right)))
    return Pairing(pairs, left_only, right_only, tolerance_ns)


def checked_pairing(left_ns: list[int], right_ns: list[int], left_name: str, right_name: str,
                    tolerance_ns: int | None = None) -> Pairing:
    """:func:`pair_by_stamp`, with an ``InputError`` saying the rates and counts when fewer than two pairs are
    found or more than ``UNPAIRED_LIMIT`` of either side is unpaired. A few unpaired frames are left out (never
    paired with a neighbour) and :func:`unpaired_warning` says so."""
    pairing = pair_by_stamp(left_ns, right_ns, tolerance_ns)
    left_hz, right_hz = rate_hz(np.asarray(left_ns)), rate_hz(np.asarray(right_ns))
    summary = (f"{left_name} at {left_hz:.3g} Hz ({len(left_ns)} frames), {right_name} at {right_hz:.3g} Hz "
               f"({len(right_ns)} frames): {pairing.unpaired} frames unpaired "
               f"(stamps {pairing.tolerance_ns / 1e6:.3g} ms apart at most pair up)")
    too_many = (len(pairing.left_only) > UNPAIRED_LIMIT * max(len(left_ns), 1)
                or len(pairing.right_only) > UNPAIRED_LIMIT * max(len(right_ns), 1))
    if len(pairing.pairs) < 2 or too_many:
        raise InputError(f"left and right do not pair up by timestamp: {summary}; expected one right frame with "
                         f"each left frame's stamp")
    return replace(pairing, summary=summary)


def unpaired_warning(pairing: Pairing) -> list[str]:
    """The warning for a pairing that left frames out (none when every frame found its partner)."""
    return [f"{pairing.summary}; the unpaired frames are left out"] if pairing.unpaired else []
