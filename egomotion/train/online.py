"""Online adaptation: fine-tune a stream's model on the stream's own recent frames, and keep the new weights only
if they explain frames they were not trained on better.

A :class:`FrameRing` holds a stream's last frames, at the model's input size (what the networks see of them
anyway), as consecutive pairs. :func:`adapt_round` splits a snapshot of it (:func:`split_held_back`): the most
recent ``held_back`` pairs are not trained on; the older frames are, with the adaptation's training
(:func:`egomotion.train.adapt.fine_tune_config`: the paper's losses, the RANSAC refinement losses, the classical
front end's pseudo-labels at 0.1) from the stream's current weights. The photometric loss of the old and the new
weights on the held-back pairs (:func:`egomotion.train.adapt.mean_photometric`) is the first test
(:func:`should_swap`); a lower photometric loss does not always mean better poses, so with a :class:`PoseReferee`
the new weights must also estimate the held-back pairs' motions no further from the classical front end's than
the old weights do (:func:`pose_disagreement`, :func:`decide`); a swap can then be judged again on the frames that
came after it (:func:`judge_probation`) and rolled back. No ground truth is read. The streaming worker runs such
rounds in the background (``worker.adaptation``).
"""
from __future__ import annotations

import logging
import math
import shutil
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Literal

import numpy as np

from ..camera import Camera
from ..images import resize, to_gray
from .sources import StereoSource, read_through_source

if TYPE_CHECKING:
    from ..estimator import Estimator

log = logging.getLogger(__name__)
NAME = "stream"  # the in-memory source's name (its cache keys); one source per round, so one name serves


@dataclass(frozen=True)
class RingFrame:
    """One frame of a stream as the ring keeps it: its sequence number and its images at the ring's size."""

    seq: int
    left: np.ndarray
    right: np.ndarray


@dataclass(frozen=True)
class RingSnapshot:
    """The ring's frames at one moment (oldest first; each one follows the frame before it) and their camera."""

    frames: tuple[RingFrame, ...]
    camera: Camera  # at the ring's size


class FrameRing:
    """The last ``capacity`` frames of one stream, resized to ``size`` (width, height) and, with ``grey`` (a model
    of grey images), made grey first, as the training dataset would: each paired with the one before it. Bounded:
    ``capacity`` frames of two images at ``size``. Not thread-safe: its stream's thread adds, and hands
    :meth:`snapshot` (immutable) to whoever trains."""

    def __init__(self, capacity: int, size: tuple[int, int], grey: bool = False) -> None:
        if capacity < 2:
            raise ValueError(f"a ring holds at least one pair (2 frames), got {capacity}")
        self.capacity, self.size, self.grey = capacity, (int(size[0]), int(size[1])), grey
        self._frames: deque[RingFrame] = deque(maxlen=capacity)
        self._camera: Camera | None = None  # the native camera of the frames held
        self.fresh = 0  # frames added since the last snapshot

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def full(self) -> bool:
        return len(self._frames) == self.capacity

    def add(self, seq: int, left: np.ndarray, right: np.ndarray, camera: Camera) -> None:
        """Keep this frame, paired with the last one held; a frame with another calibration starts the ring anew
        (a pair needs one camera)."""
        if self._camera is not None and camera != self._camera:
            self.clear()
        self._camera = camera
        if self.grey:
            left, right = to_gray(left), to_gray(right)
        self._frames.append(RingFrame(seq, resize(left, *self.size), resize(right, *self.size)))
        self.fresh += 1

    def clear(self) -> None:
        """Forget every frame: the next frame added does not pair with the last one (the stream restarted)."""
        self._frames.clear()
        self._camera = None
        self.fresh = 0

    def snapshot(self) -> RingSnapshot:
        """The frames held now (``fresh`` counts from here)."""
        if self._camera is None:
            raise ValueError("the ring holds no frame")
        self.fresh = 0
        return RingSnapshot(tuple(self._frames), self._camera.scaled(*self.size))


def split_held_back(frames: tuple[RingFrame, ...], held_back: int) -> tuple[tuple[RingFrame, ...],
                                                                           tuple[RingFrame, ...]]:
    """(frames to train on, frames held back): the last ``held_back`` pairs (``held_back + 1`` frames) are held
    back, the frames before them trained on; no frame is in both, so the held-back pairs are unseen. ``ValueError``
    when either part would hold no pair."""
    if held_back < 1:
        raise ValueError(f"at least one pair must be held back, got {held_back}")
    train, held = frames[:-(held_back + 1)], frames[-(held_back + 1):]
    if len(held) < held_back + 1 or len(train) < 2:
        raise ValueError(f"{len(frames)} frames cannot give {held_back} held-back pair(s) and a pair to train on "
                         f"(at least {held_back + 3} frames)")
    return train, held


def should_swap(before: float, after: float, margin: float) -> bool:
    """Whether weights whose held-back photometric loss went from ``before`` to ``after`` replace the old ones:
    only when it fell by at least ``margin`` of ``before`` (0.02: by 2 %), so that noise never swaps; a loss that
    is not finite never does."""
    return math.isfinite(before) and math.isfinite(after) and after <= before * (1.0 - margin)


STILL_M = 0.05  # a pair's reference translation counts as at least this (m): a standing vehicle's 1 cm is no scale


def pose_disagreement(poses: list[np.ndarray], reference: list[np.ndarray | None]) -> float:
    """How far pair motions (4x4 ``T(t->t+1)``) are from the reference's, a mean over the pairs of
    ``|t - t_ref| / max(|t_ref|, STILL_M)`` plus the angle (radians) of ``R_ref^T R``: both are fractions of the
    distance driven, since a heading off by θ radians displaces each later metre by θ metres, as a relative
    translation error θ does (KITTI's t_rel, what the swap is meant to improve, counts both). A pair the
    reference has no estimate of is given as None there and skipped; NaN when none is left. ``ValueError`` when
    the lists differ in length or a pose is not 4x4."""
    from ..evaluation.odometry import rotation_angles  # here, not at import: a worker's start-up needs none of it

    if len(poses) != len(reference):
        raise ValueError(f"{len(poses)} poses against {len(reference)} reference poses")
    scores = []
    for pose, ref in zip(poses, reference):
        if ref is None:
            continue
        pose, ref = np.asarray(pose, float), np.asarray(ref, float)
        if pose.shape != (4, 4) or ref.shape != (4, 4):
            raise ValueError(f"poses are 4x4, got {pose.shape} against {ref.shape}")
        translation = np.linalg.norm(pose[:3, 3] - ref[:3, 3]) / max(np.linalg.norm(ref[:3, 3]), STILL_M)
        scores.append(translation + float(rotation_angles(ref[:3, :3].T @ pose[:3, :3])))
    return float(np.mean(scores)) if scores else math.nan


Outcome = Literal["swapped", "kept"]
# why a round kept the old weights: the photometric test failed; the pose check did (the new weights' motions
# were further from the classical ones); the pose check could not judge (it raised, or the referee estimated no
# held-back pair)
KeptReason = Literal["photometric", "pose", "pose_check_failed"]


def decide(before: float, after: float, margin: float, pose_before: float | None = None,
           pose_after: float | None = None) -> tuple[Outcome, KeptReason | None]:
    """The round's outcome and, when kept, why: swapped only if :func:`should_swap` (photometric ``before`` ->
    ``after`` by ``margin``) and, with a pose check (both pose scores given, :func:`pose_disagreement` of the old
    and the new weights), ``pose_after <= pose_before``: new weights that agree with the classical front end no
    worse than the old ones. Pose scores None: no pose check. A pose score that is not finite cannot judge: kept.
    ``ValueError`` when only one pose score is given."""
    if (pose_before is None) != (pose_after is None):
        raise ValueError(f"the pose check needs both scores, got {pose_before} and {pose_after}")
    if not should_swap(before, after, margin):
        return "kept", "photometric"
    if pose_before is None:
        return "swapped", None
    if not (math.isfinite(pose_before) and math.isfinite(pose_after)):
        return "kept", "pose_check_failed"
    return ("swapped", None) if pose_after <= pose_before else ("kept", "pose")


@dataclass(frozen=True)
class PoseReferee:
    """The estimators of a round's pose check: ``build(checkpoint)`` makes the stream's learned estimator on those
    weights (its estimator settings, exact refinement, as the stream runs them), ``classical`` is the same
    configuration with the classical front end (the referee the model was distilled from)."""

    build: Callable[[str], "Estimator"]
    classical: "Estimator"


def pair_poses(estimator: "Estimator", frames: tuple[RingFrame, ...], camera: Camera) -> list[np.ndarray | None]:
    """Each consecutive pair's ``T(t->t+1)`` as ``estimator`` gives it, every pair on its own (None where it has no
    estimate)."""
    poses = []
    for first, second in zip(frames, frames[1:]):
        motion = estimator.step(first.left, first.right, second.left, camera)
        poses.append(motion.pose if motion.ok else None)
    return poses


CLASSICAL = "classical"  # the referee's classical estimator in a PoseMemo, beside the checkpoints' paths


class PoseMemo:
    """The pair motions one round has estimated, by estimator (a checkpoint's path, or :data:`CLASSICAL`) and the
    pair's sequence numbers: a probation and the pose check after it score some of the same pairs with the same
    estimators, and an estimate is deterministic, so each is made once. For the frames of one snapshot only (a
    restarted stream may number other frames alike)."""

    def __init__(self) -> None:
        self._poses: dict[tuple[str, int, int], np.ndarray | None] = {}
        self.estimated = 0  # pairs estimated through the memo (the rest were known)

    def poses(self, who: str, estimator: Callable[[], "Estimator"], frames: tuple[RingFrame, ...],
              camera: Camera) -> list[np.ndarray | None]:
        """:func:`pair_poses` of ``who`` on ``frames``; ``estimator()`` is made only if a pair is not known."""
        keys = [(who, first.seq, second.seq) for first, second in zip(frames, frames[1:])]
        missing = [n for n, key in enumerate(keys) if key not in self._poses]
        if missing:
            made = estimator()
            for n in missing:
                self._poses[keys[n]] = pair_poses(made, frames[n:n + 2], camera)[0]
            self.estimated += len(missing)
        return [self._poses[key] for key in keys]


def pose_scores(referee: PoseReferee, old: str, new: str, frames: tuple[RingFrame, ...],
                camera: Camera, memo: PoseMemo | None = None) -> tuple[float, float]:
    """(old weights', new weights') :func:`pose_disagreement` with ``referee.classical`` on the pairs of
    ``frames``; a learned estimate missing counts as the identity, as the stream would chain it. ``memo``: the
    pairs already estimated by the same estimators on these frames (see :class:`PoseMemo`)."""
    memo = memo or PoseMemo()
    reference = memo.poses(CLASSICAL, lambda: referee.classical, frames, camera)

    def score(checkpoint: str) -> float:
        poses = memo.poses(checkpoint, lambda: referee.build(checkpoint), frames, camera)
        return pose_disagreement([np.eye(4) if p is None else p for p in poses], reference)

    return score(old), score(new)


Verdict = Literal["passed", "rolled_back"]


@dataclass(frozen=True)
class Probation:
    """The verdict on weights a stream swapped in, judged on frames that came after the swap (neither weights
    trained on them): ``rolled_back`` when the swapped weights' motions on them are further from the classical
    front end's than the weights before the swap (:func:`pose_disagreement`), else ``passed``."""

    verdict: Verdict
    pose_previous: float  # the weights before the swap
    pose_swapped: float  # the swapped-in weights


def judge_probation(referee: PoseReferee, previous: str, swapped: str, snapshot: RingSnapshot,
                    cancelled: Callable[[], bool] | None = None, memo: PoseMemo | None = None) -> Probation | None:
    """The probation of ``swapped`` against ``previous`` on every pair of ``snapshot`` (None: the referee estimated
    none of its pairs, no verdict). ``cancelled()``, asked first, ends it with ``RoundCancelled``. A swap can pass
    its held-back pairs' pose check by chance (a few pairs); the next ring's pairs are several times as many.
    ``memo`` keeps the estimates for the round's pose check on the same snapshot (:class:`PoseMemo`)."""
    if cancelled is not None and cancelled():
        raise RoundCancelled("the adaptation round was cancelled")
    before, after = pose_scores(referee, previous, swapped, snapshot.frames, snapshot.camera, memo)
    if not (math.isfinite(before) and math.isfinite(after)):
        return None
    return Probation("rolled_back" if after > before else "passed", before, after)


class RoundCancelled(Exception):
    """:func:`adapt_round` was cancelled (its ``cancelled()`` said True): nothing was written."""


class _Frames:
    """The images of a snapshot's frames as a :class:`StereoSource` reads them (``frames_from``). Each read first
    asks ``cancelled()``: the pseudo-labels and the first measurements read their frames one pair after another,
    so a cancelled round stops within a pair there too, not only between training steps."""

    def __init__(self, frames: tuple[RingFrame, ...], cancelled: Callable[[], bool] | None = None) -> None:
        self.frames, self.cancelled = frames, cancelled

    def image(self, position: int, right: bool) -> np.ndarray:
        if self.cancelled is not None and self.cancelled():
            raise RoundCancelled("the adaptation round was cancelled")
        frame = self.frames[position]
        return frame.right if right else frame.left


def memory_source(frames: tuple[RingFrame, ...], camera: Camera,
                  cancelled: Callable[[], bool] | None = None) -> StereoSource:
    """The frames as a training source: each frame pairs with the next (positions number them, so frames a
    dropped frame apart still pair: they are the pairs the worker estimated). ``cancelled``: see ``_Frames``."""
    return read_through_source(NAME, "stream", _Frames(frames, cancelled), len(frames), camera)


@dataclass(frozen=True)
class RoundResult:
    """What one :func:`adapt_round` did. ``checkpoint``: the new weights (``swapped`` only, else None). The pose
    scores are None when no pose check ran (none asked for, or the photometric test already kept the weights)."""

    outcome: Outcome
    checkpoint: str | None
    model_id: str  # the weights the stream runs from now on (the new ones, or the old ones kept)
    previous_model_id: str  # the weights the round started from
    photometric_before: float  # the old weights' photometric loss on the held-back pairs
    photometric_after: float  # the trained weights' on the same pairs
    steps: int
    seconds: float  # the whole round (pseudo-labels, training, both measurements)
    train_pairs: int  # pairs trained on (both time orders)
    held_back_pairs: int  # pairs measured on (both time orders)
    first_seq: int  # the frames of the round, oldest
    last_seq: int  # and newest (the held-back pairs end there)
    kept_reason: KeptReason | None = None  # why the old weights were kept (``kept`` only)
    pose_before: float | None = None  # the old weights' pose_disagreement with the classical front end
    pose_after: float | None = None  # the trained weights'
    error: str | None = None  # what broke the pose check (``pose_check_failed`` only)

    def to_dict(self) -> dict:
        return asdict(self)


def adapt_round(snapshot: RingSnapshot, init: str | Path, out: str | Path, held_back: int, minutes: float,
                steps: int, margin: float, teacher_weight: float = 0.1, seed: int = 0,
                should_stop: Callable[[int], bool] | None = None,
                cancelled: Callable[[], bool] | None = None, referee: PoseReferee | None = None,
                memo: PoseMemo | None = None) -> RoundResult:
    """Fine-tune the weights ``init`` on the snapshot's older frames for ``minutes`` or ``steps`` (whichever ends
    first; ``should_stop(step)``, asked after each step, may end it sooner), measure the old and new weights on its
    last ``held_back`` pairs and swap (:func:`decide`): write the new weights to ``out/model.ckpt`` only if they
    pass. With a ``referee``, new weights that pass the photometric test are written there first and both weights'
    held-back motions scored (:func:`pose_scores`); the file is deleted when the pose check refuses them, and a pose
    check that raises keeps the old weights (``pose_check_failed``, its ``error`` reported), never failing the
    round; ``memo``: the snapshot's pairs already estimated by the referee's estimators (a probation's on it),
    which the pose check then reuses. ``out`` is the round's folder: only that file is left in it. ``cancelled()``,
    asked at each frame read, once trained and before the pose check, ends the round with ``RoundCancelled``,
    nothing written. Raises ``ValueError`` for a snapshot too short to split, ``CheckpointError`` for a bad
    ``init``, and whatever training raises."""
    from ..models.checkpoint import read_header, save_checkpoint
    from .adapt import fine_tune_config, mean_photometric
    from .dataset import StereoPairDataset, build_pairs
    from .trainer import Trainer

    started = time.perf_counter()
    train, held = split_held_back(snapshot.frames, held_back)
    header = read_header(init)
    size = tuple(header["network"]["input_size"])
    if size != tuple(snapshot.camera.size):
        raise ValueError(f"the ring's frames are {snapshot.camera.width}x{snapshot.camera.height}, the model's "
                         f"input size is {size[0]}x{size[1]}")
    out = Path(out)
    config = fine_tune_config(init, out / "train", minutes, teacher_weight, steps=steps, size=size, seed=seed,
                              threads=None)  # None: the worker's own torch threads, never changed here
    trainer = Trainer(config, sources=[memory_source(train, snapshot.camera, cancelled)])
    source = memory_source(held, snapshot.camera, cancelled)
    measured = StereoPairDataset([source], build_pairs([source]), size, trainer.networks.config.image_channels,
                                 config.resize)
    indices = list(range(len(measured)))
    before = mean_photometric(trainer, indices, measured)
    summary = trainer.run(should_stop=should_stop)
    shutil.rmtree(out / "train", ignore_errors=True)  # the trainer's log and last.ckpt (with its optimizer state)
    if cancelled is not None and cancelled():
        raise RoundCancelled("the adaptation round was cancelled")
    after = mean_photometric(trainer, indices, measured)
    previous = str(header.get("model_id"))
    outcome, reason = decide(before, after, margin)
    checkpoint, model_id, scores, error = None, previous, (None, None), None
    if outcome == "swapped":
        checkpoint = str(out / "model.ckpt")
        model_id = save_checkpoint(checkpoint, trainer.networks, step=trainer.step,
                                   train={"adapted_from": previous, "stream_frames": [train[0].seq, held[-1].seq],
                                          "held_back_pairs": held_back, "teacher_weight": teacher_weight})
        if referee is not None:
            scores, error = _checked_poses(referee, str(init), checkpoint, held, snapshot.camera, cancelled, memo)
            outcome, reason = ("kept", "pose_check_failed") if error else decide(before, after, margin, *scores)
        if outcome == "kept":
            Path(checkpoint).unlink(missing_ok=True)
            checkpoint, model_id = None, previous
    return RoundResult(outcome, checkpoint, model_id, previous, before, after, int(summary["steps"]),
                       time.perf_counter() - started, len(trainer.dataset), len(measured), train[0].seq,
                       held[-1].seq, reason, *scores, error)


def _checked_poses(referee: PoseReferee, old: str, new: str, held: tuple[RingFrame, ...], camera: Camera,
                   cancelled: Callable[[], bool] | None, memo: PoseMemo | None = None
                   ) -> tuple[tuple[float | None, float | None], str | None]:
    """:func:`pose_scores`, or (None, None) and the error that broke it: the round then keeps the old weights (its
    caller, a worker, serves on); a cancel still ends the round (``RoundCancelled``, the new weights deleted)."""
    if cancelled is not None and cancelled():
        Path(new).unlink(missing_ok=True)
        raise RoundCancelled("the adaptation round was cancelled")
    try:
        scores = pose_scores(referee, old, new, held, camera, memo)
    except Exception as exc:  # a broken check must not stop the stream's adaptation, only this swap
        log.exception("the pose check failed: the old weights are kept")
        return (None, None), f"{type(exc).__name__}: {exc}"
    if not all(math.isfinite(score) for score in scores):
        return (None, None), "the classical front end estimated none of the held-back pairs"
    return scores, None
