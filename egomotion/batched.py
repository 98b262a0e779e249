"""The front end of several pairs in one network forward: how a worker serving many vehicles batches its inference.

Only a front end with ``predict_batch`` (the learned one: :meth:`egomotion.frontends.learned.LearnedFrontend.
predict_batch`) and no motion prior batches: its pairs are independent of each other's guides, so pairs of
different vehicles can share a forward. Everything else stays the :class:`egomotion.estimator.Estimator`'s
one-pair ``measure``; :meth:`Estimator.solve` then runs on each measurement as usual.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .camera import Camera
from .estimator import Estimator, Measurement, PreparedFrame


@dataclass(frozen=True, eq=False)
class BatchedPair:
    """One pair of a batch, as :meth:`Estimator.measure` takes it (no guide: batched front ends take none)."""

    left_t: np.ndarray
    right_t: np.ndarray | None
    left_t1: np.ndarray
    camera: Camera
    prepared: PreparedFrame | None = None


def batches(estimator: Estimator) -> bool:
    """Whether ``estimator``'s front end can run several pairs in one forward (:func:`measure_batch`)."""
    # duck-typed estimators (the OpenCV peer) have no such front end
    return (hasattr(getattr(estimator, "frontend", None), "predict_batch")
            and not getattr(estimator, "uses_motion_prior", False))


def measure_batch(estimator: Estimator, pairs: Sequence[BatchedPair]) -> list[Measurement]:
    """:meth:`Estimator.measure` of each pair, the front end run once for all of them (one flow forward, one
    disparity forward for the pairs without a prepared disparity). Each measurement is that pair's own
    ``measure`` to float32 rounding (tests/stream/test_fleet_batching.py); ``measure_ms`` is the batch's wall time.
    Raises ``ValueError`` for an estimator whose front end does not batch, and what ``measure`` raises for a bad
    pair (then for the whole batch: measure the pairs alone to find which)."""
    if not batches(estimator):
        raise ValueError(f"the {estimator.frontend.name} front end does not batch pairs (it needs predict_batch and "
                         f"no motion prior)")
    started = time.perf_counter()
    items, cameras, preprocess = [], [], []
    for pair in pairs:
        t0 = time.perf_counter()
        prepared = pair.prepared
        if prepared is not None and not prepared.belongs_to(pair.left_t, pair.right_t, pair.camera):
            prepared = None
        if prepared is not None:
            left_t, right_t = prepared.images
        else:
            left_t = estimator._prepare(pair.left_t, "left_t", pair.camera)
            right_t = estimator._prepare_right(pair.right_t, pair.camera)
        left_t1 = estimator._prepare(pair.left_t1, "left_t1", pair.camera)
        camera = estimator.processing_camera(pair.camera)
        state = prepared.frontend_state if prepared is not None else None
        items.append((left_t, right_t, left_t1, camera, state))
        cameras.append((camera, prepared))
        preprocess.append((time.perf_counter() - t0) * 1e3)
    outputs = estimator.frontend.predict_batch(items)
    measure_ms = (time.perf_counter() - started) * 1e3
    measurements = []
    for out, (camera, prepared), preprocess_ms in zip(outputs, cameras, preprocess):
        timings = {"preprocess": preprocess_ms, **out.timings_ms}
        if prepared is not None:
            timings["prepared_ahead"] = prepared.prepare_ms  # spent before this step, not in its total
        measurements.append(Measurement(out, camera, timings, measure_ms))
    return measurements
