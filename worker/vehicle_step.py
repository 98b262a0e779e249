"""One vehicle's step: a frame the processing thread chose to estimate is decoded, paired with the vehicle's previous
frame and estimated, and its answer published; the per-vehicle rules (pairing resets, the motion prior and its
restart fallback, the sparse guide, the windowed refinement) are applied in ``VehicleStep.process`` alone."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from egomotion.batched import BatchedPair, joins_batch
from egomotion.camera import Camera
from egomotion.concurrency import concurrently
from egomotion.estimator import Estimator, Measurement
from egomotion.images import ImageError
from egomotion.motion import Motion
from egomotion.odometry import HeldFrame
from egomotion.protocol import (
    Adaptation,
    EncodedDepth,
    Frame,
    FrameHeader,
    FrameLimits,
    ProtocolError,
    RefinedPose,
    ResultHeader,
    decode_frame,
    encode_depth_blob,
    pose_list,
)

from .adaptation import Adapter
from .context import ServingContext
from .inbox import Pending
from .state import VehicleState

log = logging.getLogger("egomotion.worker")


class VehicleStep:
    """Estimates the frames of the vehicles a worker serves (processing thread only)."""

    def __init__(self, context: ServingContext, estimator: Estimator, limits: FrameLimits, viewer: Any = None,
                 adapter: Adapter | None = None) -> None:
        """``estimator``: the worker's, each new vehicle's (a vehicle's own after an adaptation swap: its state's)."""
        self.settings, self.worker_id, self.stats, self.results = (context.settings, context.worker_id,
                                                                   context.stats, context.results)
        self.estimator = estimator
        self.limits = limits
        self.viewer = viewer  # the live Foxglove server (egomotion.foxglove.live.LiveServer), or None
        self.adapter = adapter  # the background adaptation of the vehicles' models (adapt_vehicles), or None

    def prepare_ahead(self, vehicle: str, state: VehicleState | None) -> None:
        """While nothing waits: the per-frame work of the vehicle's next step (resize, SGBM disparity) on the
        frame it will start from, so the next frame's latency lacks it. Work the next step needs anyway,
        done only when no other frame is waiting; a failure here only means the step does it itself."""
        if state is None:
            return
        try:
            state.odometry.prepare_previous()
        except Exception as exc:  # the step reports the problem with the frame itself
            log.debug("prepare ahead failed: %s", exc, extra={"worker_id": self.worker_id, "vehicle_id": vehicle})

    def _resolve_camera(self, header: FrameHeader, state: VehicleState) -> Camera:
        if header.camera is not None:
            camera = header.camera.to_camera()
            if header.camera_ref is not None:
                state.camera_refs[header.camera_ref] = camera
            return camera
        camera = state.camera_refs.get(header.camera_ref or "")
        if camera is None:
            raise ProtocolError("unknown_calibration", f"camera_ref {header.camera_ref!r} was never sent inline to "
                                                       f"worker {self.worker_id}; send the calibration inline")
        return camera

    def _decode(self, header: FrameHeader, item: Pending, state: VehicleState) -> tuple[Frame, Camera]:
        """The whole frame and its calibration; ``ProtocolError`` names what is wrong with them."""
        frame = decode_frame(item.payload, self.limits)
        camera = self._resolve_camera(frame.header, state)
        if (frame.left.shape[1], frame.left.shape[0]) != camera.size:
            raise ProtocolError("wrong_shape", f"images are {frame.left.shape[1]}x{frame.left.shape[0]}, the "
                                               f"calibration '{header.camera_ref}' is {camera.width}x{camera.height}")
        return frame, camera

    def process(self, vehicle: str, header: FrameHeader, item: Pending, state: VehicleState) -> bool:
        """Decode, pair and estimate one frame, then publish its answer (one answer per frame, whatever happens).

        False when the frame was rejected for its content (its blobs or calibration: ``ProtocolError``), before the
        pairing saw it; True otherwise."""
        pair = self.begin(vehicle, header, item, state)
        if isinstance(pair, PairInWork):
            self.finish(pair, self.measure(pair))
            return True
        return pair

    def begin(self, vehicle: str, header: FrameHeader, item: Pending, state: VehicleState) -> PairInWork | bool:
        """The first part of :meth:`process`: decode the frame and pair it. A frame that is not estimated (rejected
        for its content: False; a reset, answered ``no_estimate``: True) is answered here; else the pair to
        measure (then :meth:`finish`), alone (:meth:`measure`) or batched with other vehicles' pairs."""
        started = time.time()
        timings = {"queue": (started - item.received) * 1e3}
        t0 = time.perf_counter()
        try:
            frame, camera = self._decode(header, item, state)
        except ProtocolError as exc:
            self.results.error(vehicle, header, item, exc.code, exc.detail)
            return False
        item.payload = b""  # decoded: free the bytes early
        timings["decode"] = (time.perf_counter() - t0) * 1e3
        reason = state.reset_reason(header.seq, camera)
        base = dict(vehicle_id=vehicle, seq=header.seq, capture_time=header.capture_time,
                    worker_id=self.worker_id, received_time=item.received,
                    frontend=state.estimator.frontend.name, model_id=state.estimator.frontend.model_id)
        if reason is not None:
            state.start_chain(header.seq, frame.left, frame.right, camera)
            self._keep(state, header.seq, frame, camera, restart=True)
            self.stats["reset"] += 1
            result = ResultHeader(status="no_estimate", reason=f"no previous frame to pair with ({reason})",
                                  reset=True, reset_reason=reason, accumulated_pose=pose_list(state.accumulated),
                                  origin_seq=state.origin_seq, timings_ms=self._finish(timings, started),
                                  refined_poses=self._refined_poses(state), adaptation=self._report(state), **base)
            self.results.publish(vehicle, result)
            return True
        return PairInWork(vehicle, header, item, state, frame, camera, state.previous, timings, started, base)

    def measure(self, pair: PairInWork) -> Measurement | Exception:
        """The pair's front end alone (the vehicle's sequence guides it), or the exception it raised."""
        try:
            return pair.state.odometry.measure(pair.header.seq, pair.frame.left, pair.camera)
        except Exception as exc:  # answered by finish(), like a failure of the geometry
            return exc

    def batched_pair(self, pair: PairInWork) -> BatchedPair | None:
        """The pair as :func:`egomotion.batched.measure_batch` takes it (with its vehicle's motion prior), or None
        where it may not join a batch (:func:`egomotion.batched.joins_batch`: a chain's restart, guided by its own
        sparse estimate): :meth:`measure` it alone."""
        held = pair.previous
        guide = pair.state.odometry.guide(held.index, pair.header.seq)
        if not joins_batch(pair.state.estimator, guide):
            return None
        return BatchedPair(held.left, held.right, pair.frame.left, pair.camera, held.prepared, guide.prior)

    def finish(self, pair: PairInWork, measurement: Measurement | Exception) -> None:
        """The second part of :meth:`process`: the geometry on the pair's ``measurement`` (or the front end's
        failure), the vehicle's sequence advanced and the answer published, then the windowed refinement."""
        vehicle, header, item, state = pair.vehicle, pair.header, pair.item, pair.state
        try:
            if isinstance(measurement, Exception):
                raise measurement
            # with the symmetric disparity the geometry needs this frame's disparity now, not once the answer is out
            # (the next pair's, made once for both)
            following = state.odometry.prepare_following(pair.frame.left, pair.frame.right, pair.camera)
            # the depth map is known once the front end is done: encode it while the geometry runs
            depth, motion = concurrently(lambda: self._encoded_depth(measurement),
                                         lambda: state.estimator.solve(measurement, following))
        except ImageError as exc:
            state.fail(f"previous frame was rejected: {exc}")
            self.results.error(vehicle, header, item, "wrong_shape", str(exc))
            return
        except Exception as exc:
            log.error("estimator failed: %s: %s", type(exc).__name__, exc, exc_info=exc,
                      extra={"worker_id": self.worker_id, "vehicle_id": vehicle})
            state.fail("the estimator failed on the previous frame")
            self.results.error(vehicle, header, item, "internal", f"estimator failed: {type(exc).__name__}: {exc}")
            return
        previous, timings = pair.previous, pair.timings
        state.advance(header.seq, pair.frame.left, pair.frame.right, pair.camera, motion, following)
        if motion.ok:  # a pair the worker could not estimate is no pair to adapt on
            self._keep(state, header.seq, pair.frame, pair.camera, restart=False)
        timings.update({f"estimator_{k}": v for k, v in motion.timings_ms.items()})
        self.stats[motion.status] += 1
        result = ResultHeader(
            status=motion.status, reason=motion.reason, prev_seq=previous.index, pose=pose_list(motion.pose),
            v=[float(x) for x in motion.v], w=[float(x) for x in motion.w],
            accumulated_pose=pose_list(state.accumulated), origin_seq=state.origin_seq,
            inlier_ratio=float(motion.inlier_ratio), timings_ms=self._finish(timings, pair.started),
            refined_poses=self._refined_poses(state), adaptation=self._report(state), **pair.base,
        )
        self.results.publish(vehicle, result, motion.inlier_mask if self.settings.send_mask else None, depth,
                             motion.valid_mask if self.settings.send_valid_mask else None)
        if self.viewer is not None:
            self._show(vehicle, header, previous.left, motion, state.accumulated)
        # the windowed refinement once the answer is out: what it changes goes with the vehicle's next answer
        state.odometry.refine(previous.index, header.seq, measurement, motion)

    def _show(self, vehicle: str, header: FrameHeader, left: np.ndarray, motion: Motion, pose: np.ndarray) -> None:
        """The answered pair on the vehicle's live Foxglove channels (after the answer: never in its way)."""
        from egomotion.foxglove.channels import PairView

        try:
            self.viewer.log(vehicle, PairView(pose=pose, stamp_s=header.capture_time, left=left,
                                              inlier_mask=motion.inlier_mask, valid_mask=motion.valid_mask,
                                              depth=motion.depth))
        except Exception:  # a viewer's trouble must not stop the vehicle's results
            log.exception("could not show a result in Foxglove", extra={"worker_id": self.worker_id,
                                                                        "vehicle_id": vehicle})

    def _encoded_depth(self, measurement: Measurement) -> EncodedDepth | None:
        """The step's depth map in the result's encoding (the same map ``Motion.depth`` holds), if sent."""
        if not self.settings.send_depth:
            return None
        depth = measurement.camera.depth_from_disparity(measurement.output.disparity)
        return encode_depth_blob(depth, self.settings.depth_encoding)

    @staticmethod
    def _refined_poses(state: VehicleState) -> list[RefinedPose] | None:
        """The poses the vehicle's window refined after its previous answer, for this answer (None: none)."""
        refined = state.odometry.take_refined()
        return [RefinedPose(prev_seq=a, seq=b, pose=pose_list(pose)) for a, b, pose in refined] or None

    def _keep(self, state: VehicleState, seq: int, frame: Frame, camera: Camera, restart: bool) -> None:
        """An estimated frame (``restart``: one that starts a chain) into the vehicle's ring of recent frames, when
        the worker adapts; a failure here costs the ring, never the answer."""
        if self.adapter is None:
            return
        if state.adaptation is None:
            state.adaptation = self.adapter.vehicle()
        try:
            self.adapter.keep(state.vehicle_id, state.adaptation, seq, frame.left, frame.right, camera, restart,
                              state.estimator.frontend.model_id)
        except Exception:
            log.exception("could not keep a frame for adaptation", extra={"worker_id": self.worker_id,
                                                                         "vehicle_id": state.vehicle_id})
            state.adaptation.ring.clear()

    @staticmethod
    def _report(state: VehicleState) -> Adaptation | None:
        """The report of the vehicle's last adaptation round, once: on the first answer after it ended."""
        adaptation = state.adaptation
        if adaptation is None or adaptation.report is None:
            return None
        report, adaptation.report = adaptation.report, None
        return report

    @staticmethod
    def _finish(timings: dict[str, float], started: float) -> dict[str, float]:
        timings["worker_total"] = timings.get("queue", 0.0) + (time.time() - started) * 1e3
        return timings


@dataclass
class PairInWork:
    """A frame decoded and paired with the vehicle's held frame, waiting for its front end (alone or batched)."""

    vehicle: str
    header: FrameHeader
    item: Pending
    state: VehicleState
    frame: Frame
    camera: Camera
    previous: HeldFrame  # the held frame the pair starts from
    timings: dict[str, float]
    started: float  # worker clock when the step began
    base: dict[str, Any]  # the answer's fields known at the start
