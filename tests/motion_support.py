"""Comparing runs' motions in the tests: the same status, reason, pose and per-pixel maps, bit for bit."""
from __future__ import annotations

import numpy as np


def assert_same_motions(a, b) -> None:
    """``a`` and ``b`` (lists of ``Motion``) are the same motions in the same order."""
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert (x.status, x.reason) == (y.status, y.reason)
        np.testing.assert_array_equal(x.pose, y.pose)
        np.testing.assert_array_equal(x.inlier_mask, y.inlier_mask)
        np.testing.assert_array_equal(x.depth, y.depth)
