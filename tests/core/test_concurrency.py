"""egomotion.concurrency: two calls at once, errors in order, and a pool that survives a fork."""
from __future__ import annotations

import multiprocessing
import threading

import numpy as np
import pytest

from egomotion.concurrency import both, concurrently
from egomotion.protocol import codecs


def test_runs_both_on_two_threads_and_keeps_the_order():
    seen: list[str] = []
    first, second = concurrently(lambda: seen.append(threading.current_thread().name) or "a",
                                 lambda: seen.append(threading.current_thread().name) or "b")
    assert (first, second) == ("a", "b")
    assert len(set(seen)) == 2  # the first ran on a helper thread


def test_the_first_error_is_raised_before_the_second():
    def fail(name):
        raise ValueError(name)

    with pytest.raises(ValueError, match="left"):
        both(fail, "left", "right")
    with pytest.raises(ValueError, match="right"):
        both(lambda name: fail(name) if name == "right" else name, "left", "right")


def _encode_pair_sizes(image):
    first, second = both(lambda img: codecs.encode_image(img, "png"), image, image)
    return len(first), len(second)


def test_works_in_a_child_forked_after_first_use():
    """The pool keeps helper threads; a child forked after its first use must not wait on the parent's."""
    image = np.arange(64 * 48, dtype=np.uint8).reshape(48, 64)
    _encode_pair_sizes(image)  # the pool exists in this process
    with multiprocessing.get_context("fork").Pool(1) as pool:
        sizes = pool.apply_async(_encode_pair_sizes, (image,)).get(timeout=30)
    assert sizes[0] == sizes[1] > 0
