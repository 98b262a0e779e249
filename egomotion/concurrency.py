"""Two pieces of GIL-free work at once: the one helper pool that the codecs, the resize of a stereo pair and
the classical front end share.

OpenCV (codecs, resize, SGBM, DIS) releases the GIL, so two such calls on two threads take about the time of
the longer one when a core is free.
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, TypeVar

A = TypeVar("A")
B = TypeVar("B")
T = TypeVar("T")
R = TypeVar("R")

_pool: tuple[int, ThreadPoolExecutor] | None = None  # (pid that made it, pool)
_pool_lock = threading.Lock()


def available_cores() -> int:
    """The cores this process may run on: its CPU affinity where the OS has one, else the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _helper_pool() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        # a forked child inherits the pool object but not its threads: it makes its own
        if _pool is None or _pool[0] != os.getpid():
            _pool = (os.getpid(), ThreadPoolExecutor(max_workers=4, thread_name_prefix="egomotion-helper"))
        return _pool[1]


def concurrently(first: Callable[[], A], second: Callable[[], B]) -> tuple[A, B]:
    """``(first(), second())``, ``first`` on a helper thread while ``second`` runs here. An exception from either
    is raised, the first's before the second's. Neither may itself call ``concurrently`` (the pool is small)."""
    future = _helper_pool().submit(first)
    try:
        second_result = second()
    except BaseException:
        future.result()  # the first's error, if it has one, takes precedence
        raise
    return future.result(), second_result


def both(function: Callable[[T], R], first: T, second: T) -> tuple[R, R]:
    """``(function(first), function(second))`` at once: the two images of a stereo pair (~0.6 ms saved per
    PNG pair at 448x128)."""
    return concurrently(lambda: function(first), lambda: function(second))
