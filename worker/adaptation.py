"""Background adaptation of each vehicle's model (worker setting ``adapt_vehicles``; docs/streaming.md,
"Adaptation").

The processing thread keeps each vehicle's recent estimated frames in its ring (:class:`VehicleAdaptation`, an
:class:`egomotion.train.online.FrameRing`) and, once ``adapt_frames`` new ones came, hands a snapshot of it to the
:class:`Adapter`. Its one thread runs the rounds (:func:`egomotion.train.online.adapt_round`) one at a time, whatever
the fleet (one training's CPU and memory at most), resting between training steps so that it trains at most
``adapt_cpu_share`` of the wall time (:class:`Pacer`); the processing thread keeps serving meanwhile, so a slower
worker shows as its usual ``stale`` answers, never as lost frames. A round's outcome goes back through the work
queue (``("adapted", vehicle, outcome)``): the processing thread alone swaps a vehicle's estimator, as it alone
touches per-vehicle state, and the vehicle's next answer carries the round's report (``ResultHeader.adaptation``).
With ``adapt_pose_check`` a round also checks the new weights' held-back motions against the classical front end's
(:class:`egomotion.train.online.PoseReferee`: ``build`` and a classical estimator of the worker's settings). With
``adapt_probation`` a swap stays on probation until the vehicle's next round: the weights before it are kept, and
that round first judges the swap on its own frames, all of which came after it
(:func:`egomotion.train.online.judge_probation`), rolling it back when the swapped-in weights did worse.
"""
from __future__ import annotations

import logging
import queue
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from egomotion.camera import Camera
from egomotion.estimator import Estimator
from egomotion.estimator_options import EstimatorOptions
from egomotion.models.checkpoint import read_header
from egomotion.protocol import Adaptation, ProbationReport
from egomotion.settings.streaming import WorkerSettings
from egomotion.train.online import (FrameRing, PoseMemo, PoseReferee, RingSnapshot, RoundCancelled, adapt_round,
                                    judge_probation)

log = logging.getLogger("egomotion.worker")


class Pacer:
    """``should_stop`` of a training that may take at most ``share`` of the wall time: after each step it rests
    ``share``'s complement of the time the step took, and says True once ``cancel`` is set (at once, even while
    resting)."""

    def __init__(self, share: float, cancel: threading.Event) -> None:
        if not 0 < share <= 1:
            raise ValueError(f"the CPU share must be in (0, 1], got {share}")
        self.share, self.cancel = share, cancel
        self._since = time.perf_counter()  # the end of the last rest: the step's work began there

    def __call__(self, step: int) -> bool:
        worked = time.perf_counter() - self._since
        if self.cancel.wait(worked * (1.0 / self.share - 1.0)):
            return True
        self._since = time.perf_counter()
        return False


@dataclass
class VehicleAdaptation:
    """One vehicle's part of the adaptation (processing thread only): its recent frames, the weights it runs, and
    the report of its last round until an answer carries it."""

    ring: FrameRing
    checkpoint: str  # the weights of the vehicle's estimator (the worker's own until a swap)
    report: Adaptation | None = None
    adapted: bool = False  # its weights are a round's (their file is the worker's to delete)
    previous: str | None = None  # the weights before the last swap, while that swap is on probation
    previous_adapted: bool = False  # they are a round's

    def drop_previous(self) -> None:
        """The swap on probation stays: the weights before it are no longer needed (a round's are deleted)."""
        if self.previous is not None and self.previous_adapted:
            _remove(self.previous)
        self.previous, self.previous_adapted = None, False


@dataclass
class _Round:
    vehicle: str
    snapshot: RingSnapshot
    checkpoint: str
    model_id: str
    previous: str | None = None  # the weights before the swap on probation (adapt_probation)
    cancel: threading.Event = field(default_factory=threading.Event)


@dataclass(frozen=True)
class RoundOutcome:
    """A round's end, for the processing thread: its report and, for a swap, the vehicle's new estimator."""

    report: Adaptation
    checkpoint: str | None = None  # the new weights (swapped only; rolled back: the weights from before the swap)
    estimator: Estimator | None = None  # built on them, ready to serve (swapped and rolled back only)


class Adapter:
    """The worker's adaptation rounds (see the module doc). ``build(checkpoint)`` makes an Estimator like the
    worker's on other weights; ``deliver(vehicle, outcome)`` hands an outcome to the processing thread;
    ``referee``: the pose check's and the probation's (default: ``build`` and the classical front end of the
    worker's estimator settings, made by the first round that needs it)."""

    def __init__(self, settings: WorkerSettings, base: Estimator, build: Callable[[str], Estimator],
                 deliver: Callable[[str, RoundOutcome], None], worker_id: str,
                 referee: PoseReferee | None = None) -> None:
        if base.frontend.name != "learned":
            raise ValueError(f"adapt_vehicles adapts the learned front end's model; this worker runs the "
                             f"{base.frontend.name} front end")
        self.settings, self.build, self.deliver, self.worker_id = settings, build, deliver, worker_id
        self.checkpoint = str(base.frontend.checkpoint)
        self.size = tuple(base.frontend.input_size)
        self.grey = base.frontend.config.image_channels == 1  # its rings keep what the model sees
        self._own_folder = settings.adapt_dir is None
        self.folder = Path(settings.adapt_dir or tempfile.mkdtemp(prefix="egomotion-adapt-"))
        self.folder.mkdir(parents=True, exist_ok=True)
        self._rounds: queue.Queue[_Round | None] = queue.Queue()
        self._lock = threading.Lock()
        self._pending: dict[str, _Round] = {}  # asked for or running, by vehicle (at most one each)
        self._running: str | None = None
        self._count = 0
        self._last: dict[str, dict] = {}  # each vehicle's last report (the worker's status)
        self._thread: threading.Thread | None = None
        self._referee = referee  # else made by the adaptation thread's first round that needs it

    # ------------------------------------------------------------------------------- the processing thread's

    def vehicle(self) -> VehicleAdaptation:
        """A new vehicle's adaptation: an empty ring, the worker's weights."""
        return VehicleAdaptation(FrameRing(self.settings.adapt_frames, self.size, self.grey), self.checkpoint)

    def keep(self, vehicle: str, adaptation: VehicleAdaptation, seq: int, left: np.ndarray,
             right: np.ndarray | None, camera: Camera, restart: bool, model_id: str) -> None:
        """The vehicle's frame ``seq`` was estimated (``restart``: it starts a new chain, so it pairs with no frame
        before it); once ``adapt_frames`` new frames came and no round of the vehicle waits or runs, ask for one."""
        if right is None:
            return  # no stereo pair, nothing to train on
        if restart:
            adaptation.ring.clear()
        adaptation.ring.add(seq, left, right, camera)
        ring = adaptation.ring
        if ring.full and ring.fresh >= ring.capacity:
            with self._lock:
                if vehicle in self._pending:
                    return
                request = self._pending[vehicle] = _Round(vehicle, ring.snapshot(), adaptation.checkpoint, model_id,
                                                          adaptation.previous)
            self._rounds.put(request)

    def apply(self, vehicle: str, adaptation: VehicleAdaptation | None, outcome: RoundOutcome) -> bool:
        """Note a round's outcome for the vehicle (None: it is gone). True when its estimator is to be swapped for
        ``outcome.estimator``. Weights no longer needed are deleted when they are a round's: after a rollback the
        swapped-in ones; after a passed probation the ones from before the swap; after a swap without probation
        the ones it ran before (with probation those stay until the next round judges the swap)."""
        rolled_back = outcome.report.outcome == "rolled_back"
        if adaptation is None:  # the vehicle went away while its round ran (forget deleted its weights)
            if outcome.checkpoint is not None and not rolled_back:
                _remove(outcome.checkpoint)
            return False
        with self._lock:
            self._last[vehicle] = outcome.report.model_dump()
        adaptation.report = outcome.report
        if rolled_back:
            if adaptation.previous != outcome.checkpoint:  # never so (one round a vehicle), but never a swap either
                return False
            if adaptation.adapted:
                _remove(adaptation.checkpoint)
            adaptation.checkpoint, adaptation.adapted = adaptation.previous, adaptation.previous_adapted
            adaptation.previous, adaptation.previous_adapted = None, False
            return True
        if outcome.report.probation is not None or outcome.checkpoint is not None:
            # a passed probation ends it; a newer swap replaces one that could not be judged
            adaptation.drop_previous()
        if outcome.checkpoint is None:
            return False
        if self.settings.adapt_probation:
            adaptation.previous, adaptation.previous_adapted = adaptation.checkpoint, adaptation.adapted
        elif adaptation.adapted:
            _remove(adaptation.checkpoint)
        adaptation.checkpoint, adaptation.adapted = outcome.checkpoint, True
        return True

    def forget(self, vehicle: str, adaptation: VehicleAdaptation | None) -> None:
        """The vehicle is no longer served: its round stops (or never starts), its adapted weights go."""
        with self._lock:
            request = self._pending.get(vehicle)
            self._last.pop(vehicle, None)
        if request is not None:
            request.cancel.set()
        if adaptation is not None:
            if adaptation.adapted:
                _remove(adaptation.checkpoint)
            adaptation.drop_previous()

    # ------------------------------------------------------------------------------------------- lifecycle

    def start(self) -> "Adapter":
        self._thread = threading.Thread(target=self._run, name="egomotion-worker-adaptation", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Cancel every round, wait for the one running (it stops after its current step), drop a temporary
        folder."""
        with self._lock:
            for request in self._pending.values():
                request.cancel.set()
        self._rounds.put(None)
        if self._thread is not None:
            self._thread.join(timeout)
        if self._own_folder:
            shutil.rmtree(self.folder, ignore_errors=True)

    def status(self) -> dict:
        """For the worker's status: rounds run, the vehicle whose round runs, the rounds waiting, each vehicle's
        last report."""
        with self._lock:
            return {"rounds": self._count, "running": self._running,
                    "waiting": sorted(v for v in self._pending if v != self._running),
                    "vehicles": {v: dict(r) for v, r in sorted(self._last.items())}}

    # ------------------------------------------------------------------------------ the adaptation thread's

    def _run(self) -> None:
        while True:
            request = self._rounds.get()
            if request is None:
                return
            with self._lock:
                self._running = request.vehicle
            try:
                outcome = None if request.cancel.is_set() else self._round(request)
                if outcome is not None and request.cancel.is_set():  # the vehicle went (or the worker stops) late
                    if outcome.checkpoint is not None and outcome.report.outcome != "rolled_back":
                        _remove(outcome.checkpoint)  # a rollback's are the vehicle's own, which forget() handles
                elif outcome is not None:
                    self.deliver(request.vehicle, outcome)
            finally:
                with self._lock:
                    self._running = None
                    self._count += 0 if request.cancel.is_set() else 1
                    if self._pending.get(request.vehicle) is request:
                        del self._pending[request.vehicle]

    def _pose_referee(self) -> PoseReferee | None:
        """The estimators of the pose check and the probation (None with both off): the one given, else ``build``
        for the learned ones and the worker's estimator settings with the classical front end, made once. A failure
        to make it raises: the round fails and is reported, the vehicle keeps its weights."""
        if not (self.settings.adapt_pose_check or self.settings.adapt_probation):
            return None
        if self._referee is None:
            self._referee = classical_referee(self.settings, self.build)
        return self._referee

    def _round(self, request: _Round) -> RoundOutcome | None:
        """One round (None: cancelled); a failure is reported, never raised: the vehicle keeps its weights and the
        worker serves on."""
        settings, frames = self.settings, request.snapshot.frames
        out = self.folder / f"{request.vehicle}-{time.time_ns()}"
        extra = {"worker_id": self.worker_id, "vehicle_id": request.vehicle}
        started = time.perf_counter()
        memo = PoseMemo()  # the probation's estimates of the ring's last pairs serve the pose check after it
        try:
            probation = self._probation(request, extra, memo)
            if probation is not None and probation.verdict == "rolled_back":
                return RoundOutcome(Adaptation(
                    outcome="rolled_back", model_id=probation.previous_model_id,
                    previous_model_id=request.model_id, seconds=time.perf_counter() - started,
                    first_seq=frames[0].seq, last_seq=frames[-1].seq, probation=probation),
                    request.previous, self.build(request.previous))
            referee = self._pose_referee() if settings.adapt_pose_check else None
            result = adapt_round(request.snapshot, request.checkpoint, out, settings.adapt_held_back,
                                 settings.adapt_minutes, settings.adapt_steps, settings.adapt_margin,
                                 should_stop=Pacer(settings.adapt_cpu_share, request.cancel),
                                 cancelled=request.cancel.is_set, referee=referee, memo=memo)
            report = Adaptation(**{k: v for k, v in result.to_dict().items() if k in Adaptation.model_fields},
                                probation=probation)
            estimator = None if result.checkpoint is None else self.build(result.checkpoint)
        except RoundCancelled:
            shutil.rmtree(out, ignore_errors=True)
            log.info("adaptation round cancelled", extra=extra)
            return None
        except Exception as exc:
            shutil.rmtree(out, ignore_errors=True)
            log.exception("adaptation round failed: the vehicle keeps its weights", extra=extra)
            return RoundOutcome(Adaptation(outcome="failed", model_id=request.model_id,
                                           previous_model_id=request.model_id, first_seq=frames[0].seq,
                                           last_seq=frames[-1].seq, error=f"{type(exc).__name__}: {exc}"))
        log.info("adaptation round %s%s: held-back photometric loss %.5f -> %.5f, pose disagreement %s -> %s, "
                 "after %d steps in %.1f s (model %s)", report.outcome,
                 f" ({result.kept_reason})" if result.kept_reason else "", result.photometric_before,
                 result.photometric_after, _score(result.pose_before), _score(result.pose_after), result.steps,
                 result.seconds, report.model_id, extra=extra)
        if result.checkpoint is None:
            shutil.rmtree(out, ignore_errors=True)
        return RoundOutcome(report, result.checkpoint, estimator)

    def _probation(self, request: _Round, extra: dict, memo: PoseMemo) -> ProbationReport | None:
        """The verdict on the vehicle's swap on probation, on the round's frames (None: no swap on probation, or
        no verdict: the check raised or could not judge, logged; the swap stays on probation). Raises
        ``RoundCancelled``."""
        if request.previous is None or not self.settings.adapt_probation:
            return None
        try:
            probation = judge_probation(self._pose_referee(), request.previous, request.checkpoint, request.snapshot,
                                        request.cancel.is_set, memo)
            previous_model_id = str(read_header(request.previous).get("model_id"))
        except RoundCancelled:
            raise
        except Exception:  # a broken check must not stop the vehicle's adaptation, only this verdict
            log.exception("the probation of the last swap failed: it stays on probation", extra=extra)
            return None
        if probation is None:
            log.warning("the probation of the last swap could not judge: the classical front end estimated none "
                        "of the round's pairs", extra=extra)
            return None
        log.info("probation of the last swap: %s (pose disagreement %.4f before it, %.4f after)", probation.verdict,
                 probation.pose_previous, probation.pose_swapped, extra=extra)
        return ProbationReport(verdict=probation.verdict, previous_model_id=previous_model_id,
                               swapped_model_id=request.model_id, pose_previous=probation.pose_previous,
                               pose_swapped=probation.pose_swapped)


def classical_referee(settings: WorkerSettings, build: Callable[[str], Estimator]) -> PoseReferee:
    """The pose check's and the probation's referee of a worker: ``build`` for the learned estimators, the
    classical front end under the worker's estimator settings (the front end the model was distilled from)."""
    fields = {**settings.model_dump(), "frontend": "classical", "checkpoint": None}
    return PoseReferee(build, EstimatorOptions.from_fields(fields).build())


def _score(value: float | None) -> str:
    return "unchecked" if value is None else f"{value:.4f}"


def _remove(checkpoint: str) -> None:
    """Delete a round's weights and their folder (nothing else is in it)."""
    shutil.rmtree(Path(checkpoint).parent, ignore_errors=True)
