"""The front end of several pairs in one network forward: how a worker serving many vehicles batches its inference.

Only a front end with ``predict_batch`` (the learned one: :meth:`egomotion.frontends.learned.LearnedFrontend.
predict_batch`) batches: each pair brings its own motion prior (its vehicle's previous motion), so pairs of
different vehicles can share a forward. A pair that has no prior where the estimator would guide it by a sparse
estimate of its own motion (a chain's restart) is not batched (:func:`joins_batch`): it stays the
:class:`egomotion.estimator.Estimator`'s one-pair ``measure``, like everything of a front end that does not batch;
:meth:`Estimator.solve` then runs on each measurement as usual.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .camera import Camera
from .estimator import Estimator, Measurement, PreparedFrame
from .guide import PairGuide


@dataclass(frozen=True, eq=False)
class BatchedPair:
    """One pair of a batch, as :meth:`Estimator.measure` takes it; of its guide only the motion prior (the 4x4
    ``PairGuide.prior``, or None), used where the estimator uses priors."""

    left_t: np.ndarray
    right_t: np.ndarray | None
    left_t1: np.ndarray
    camera: Camera
    prepared: PreparedFrame | None = None
    prior: np.ndarray | None = None


def batches(estimator: Estimator) -> bool:
    """Whether ``estimator``'s front end can run several pairs in one forward (:func:`measure_batch`)."""
    # duck-typed estimators (the OpenCV peer) have no such front end
    return hasattr(getattr(estimator, "frontend", None), "predict_batch")


def joins_batch(estimator: Estimator, guide: PairGuide) -> bool:
    """Whether a pair with this ``guide`` may be measured in a batch: it has a prior, or the estimator does not
    guide a pair without one by a sparse estimate of its own motion (``Estimator.sparse_guides``), which is a
    one-pair ``measure``'s work."""
    return batches(estimator) and (guide.prior is not None or not getattr(estimator, "sparse_guides", False))


def measure_batch(estimator: Estimator, pairs: Sequence[BatchedPair]) -> list[Measurement]:
    """:meth:`Estimator.measure` of each pair, the front end run once for all of them (one flow forward, one
    disparity forward for the pairs without a prepared disparity). Each measurement is that pair's own
    ``measure`` with the guide ``PairGuide(prior=pair.prior)`` to float32 rounding (tests/stream/test_fleet_batching.py;
    a pair without a prior only where it :func:`joins_batch`); ``measure_ms`` is the batch's wall time.
    Raises ``ValueError`` for an estimator whose front end does not batch, and what ``measure`` raises for a bad
    pair (then for the whole batch: measure the pairs alone to find which)."""
    if not batches(estimator):
        raise ValueError(f"the {estimator.frontend.name} front end does not batch pairs (it needs predict_batch)")
    guided = estimator.uses_motion_prior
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
        prior = pair.prior if guided else None
        items.append((left_t, right_t, left_t1, camera, state, prior))
        cameras.append((camera, prepared, prior))
        preprocess.append((time.perf_counter() - t0) * 1e3)
    outputs = estimator.frontend.predict_batch(items)
    measure_ms = (time.perf_counter() - started) * 1e3
    measurements = []
    for out, (camera, prepared, prior), preprocess_ms in zip(outputs, cameras, preprocess):
        timings = {"preprocess": preprocess_ms, **out.timings_ms}
        if prepared is not None:
            timings["prepared_ahead"] = prepared.prepare_ms  # spent before this step, not in its total
        measurements.append(Measurement(out, camera, timings, measure_ms, guide=prior))
    return measurements
