"""A sequence's pairs estimated in one process, its stages overlapped on three threads."""
from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable

from ..data.base import StereoFrame
from ..data.sequence import StereoSequence
from ..estimator import Estimator, Measurement, PreparedFrame
from ..images import ImageError
from ..motion import Motion
from .sequence import SequenceOdometry

ProgressCallback = Callable[[int, int, Motion], None]  # (frames done, frames total, last motion)


class Cancelled(Exception):
    """Raised inside a sequence run when its cancel check answers True."""


def estimate_in_one_process(
    sequence: StereoSequence,
    estimator: Estimator,
    progress: ProgressCallback | None = None,
    should_cancel: Callable[[], bool] | None = None,
    overlap: bool = True,
    read_ahead: bool = True,
    keep_maps: Callable[[int], bool] | None = None,
) -> list[Motion]:
    """One Motion per consecutive frame pair of ``sequence``, each image decoded once, on this process
    (:func:`egomotion.odometry.estimate_sequence` documents the arguments and the guarantees).

    Three stages run at once, each on its own thread: decoding frame i+3 (PNG decoding releases the GIL), the
    front end of pair (i+1, i+2) (``Estimator.measure``: OpenCV or onnxruntime, also GIL-free) and the geometry of
    pair (i, i+1) (``Estimator.solve``, on the calling thread). With guides (the motion prior) the front end of a
    pair must wait for the motion before it, so the front-end thread does the next frame's own work instead
    (``Estimator.prepare``: resize, SGBM) while this pair's flow and geometry run. ``overlap=False`` runs one pair
    at a time (decoding still ahead unless ``read_ahead=False``); the motions are the same. Where the estimator
    fits each pair's t+1 disparity too (``Estimator.uses_following_disparity``) every frame is prepared before the
    geometry of the pair that ends at it, and that same preparation is the next pair's: each frame's disparity is
    still made once."""
    odometry = SequenceOdometry(estimator)
    motions: list[Motion] = []
    total = len(sequence) - 1

    def emit(motion: Motion) -> None:
        motions.append(motion)
        if progress is not None:
            progress(len(motions), total, motion)
        if keep_maps is not None and not keep_maps(len(motions) - 1):
            motions[-1] = motion.without_maps()

    final = odometry.final_motions(emit)  # with the window a motion is handed on once final

    def finish(measurement: Measurement, pair: tuple[int, int], following: PreparedFrame | None = None) -> None:
        motion = estimator.solve(measurement, following)
        odometry.record(*pair, motion)
        if final is None:
            emit(motion)
        else:
            output = measurement.output
            final.add(motion, output.flow, output.disparity, measurement.camera)

    def skipped(motion: Motion) -> None:  # no pair here: the chain breaks
        if final is None:
            emit(motion)
        else:
            final.add(motion)
        odometry.break_chain()

    with_right = estimator.uses_right_image  # the learned front end reads the left images only
    skipped_shape = estimator.processing_camera(sequence.camera).size[::-1]  # (h, w) of a skipped pair's mask
    camera = sequence.camera
    prepare_ahead = overlap and odometry.uses_guides  # else overlap runs the next pair's front end during this geometry
    preparing: tuple[StereoFrame, Future] | None = None  # (the frame, Estimator.prepare of it) done ahead
    # the pair's t+1 frame prepared for its geometry (the symmetric disparity) and then the next pair's own work
    with_following = bool(getattr(estimator, "uses_following_disparity", False))
    kept: tuple[StereoFrame, PreparedFrame | None] | None = None  # (the frame, its prepare()) without overlap

    def prepare_now(frame: StereoFrame) -> PreparedFrame | None:
        """``Estimator.prepare`` of the frame, or None where it fails (the pair's own measure reports a bad left image;
        a bad right one leaves the pair without its t+1 disparity, and the next pair reports it)."""
        try:
            return estimator.prepare(frame.left, frame.right, camera)
        except ImageError:
            return None

    def prepared_for(frame: StereoFrame) -> PreparedFrame | None:
        """The frame's prepare() if it was done ahead (an error in it: None, measure() then reports it)."""
        if preparing is None or preparing[0] is not frame:
            return None
        try:
            return preparing[1].result()
        except Exception:  # noqa: BLE001 - measure() meets the same problem and raises it for its pair
            return None

    reading: Any = ThreadPoolExecutor(max_workers=1, thread_name_prefix="frame-reader") if read_ahead else _InPlace()
    with reading as reader, \
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="frontend") as frontend:
        upcoming = reader.submit(sequence.frame, 0, with_right)
        previous: StereoFrame | None = None
        # the front end of the pair after the one being solved, and that pair's frame indices
        measuring: tuple[Future[Measurement], tuple[int, int]] | None = None
        for i in range(len(sequence)):
            if should_cancel is not None and should_cancel():
                upcoming.cancel()
                raise Cancelled()
            try:
                frame = upcoming.result()
            except Exception as error:
                if not (sequence.skip_unreadable and isinstance(error, ImageError)):
                    if measuring is not None:  # the pairs before the bad frame first, as step by step would
                        finish(measuring[0].result(), measuring[1])
                    raise
                frame = None  # skipped: sequence.unreadable names the file and the problem
            if i + 1 < len(sequence):
                upcoming = reader.submit(sequence.frame, i + 1, with_right)
            if i > 0 and (frame is None or previous is None):  # no pair here: pose held (docs/architecture.md)
                if measuring is not None:  # the pairs before it first, in sequence order
                    finish(measuring[0].result(), measuring[1])
                    measuring = None
                skipped(Motion.no_estimate(sequence.skipped_pair_reason(i), skipped_shape))
            elif previous is not None and frame is not None:  # previous is older than i-1 after a skip: a bridge
                pair = (previous.index, frame.index)
                if prepare_ahead:
                    # previous's own work: done ahead, or now (never beside the next frame's: one SGBM at a time)
                    ready = prepared_for(previous) or estimator.prepare(previous.left, previous.right, camera)
                    preparing = None
                    if i + 1 < len(sequence) or with_following:
                        preparing = (frame, frontend.submit(estimator.prepare, frame.left, frame.right, camera))
                    measurement = estimator.measure(previous.left, previous.right, frame.left, camera, ready,
                                                    odometry.guide(*pair))
                    finish(measurement, pair, prepared_for(frame) if with_following else None)
                elif with_following:
                    # one pair at a time, overlapped or not (the geometry waits for the t+1 disparity anyway): each
                    # frame prepared once, for both its pairs
                    ready = kept[1] if kept is not None and kept[0] is previous else None
                    following = prepare_now(frame)
                    finish(estimator.measure(previous.left, previous.right, frame.left, camera, ready,
                                             odometry.guide(*pair)), pair, following)
                    kept = (frame, following)
                elif not overlap and odometry.uses_guides:
                    finish(estimator.measure(previous.left, previous.right, frame.left, camera,
                                             guide=odometry.guide(*pair)), pair)
                elif not overlap:  # an estimator that takes no guide (the OpenCV peer)
                    finish(estimator.measure(previous.left, previous.right, frame.left, camera), pair)
                else:  # no guides: the next pair's front end runs while this pair's geometry does
                    ready_pair, measuring = measuring, (frontend.submit(
                        estimator.measure, previous.left, previous.right, frame.left, camera), pair)
                    if ready_pair is not None:
                        finish(ready_pair[0].result(), ready_pair[1])
            if frame is not None:
                previous = frame
        if measuring is not None:
            finish(measuring[0].result(), measuring[1])
    if final is not None:
        final.flush()
    return motions


class _InPlace:
    """An executor that runs what it is given at once, on the calling thread (``read_ahead=False``)."""

    def __enter__(self) -> "_InPlace":
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as error:  # noqa: BLE001 - handed to whoever asks for the result
            future.set_exception(error)
        return future
