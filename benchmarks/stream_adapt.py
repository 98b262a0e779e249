"""Adaptation in streaming: what a worker that adapts its vehicle's model in the background (``adapt_vehicles``)
costs in frames/s, and what the swapped weights gain over the drive, on one clip or on a set of its conditions.

    python -m benchmarks.stream_adapt [--clip 00] [--data DIR] [--conditions "k1,k1 reversed,k1 mirrored,k2"]
                                      [--frames 100] [--adapt-frames 48] [--adapt-held-back 8]
                                      [--adapt-steps 40] [--adapt-minutes 4] [--adapt-cpu-share 0.5]
                                      [--adapt-margin 0.02] [--checkpoint C] [--json OUT]

One vehicle (``VehicleClient``, lockstep: each frame sent when the previous answer came) drives a clip of the
shared data (``--clip``: KITTI 00 f0-99 by default, 06 f0-50 or the colour 02 f0-19; its first ``--frames``) at
448x128 through an embedded router to an in-process worker (learned front end, default estimator settings,
``queue`` policy and no ``max_age_ms``, so every frame is estimated), three times:

1. **off**: adaptation off: frames/s, and t_rel over the drive and over its frames after the ring (from
   ``--adapt-frames`` on: frames no round trains or judges on);
2. **on**: adaptation on; once ``--adapt-frames`` frames were estimated the round starts (trained on the older
   frames, judged on the last ``--adapt-held-back`` pairs). The vehicle keeps driving, lap after lap of the clip (a
   lap's first pair jumps from its last frame: estimated like any other, in no figure), until the round ends:
   frames/s while the round ran, against the off pass;
3. **adapted**: adaptation off, the worker on the round's weights (when it swapped them): t_rel as in 1.

After a swap, the worker's probation (``adapt_probation``) is judged as its next round would judge it: both weights
scored against the classical front end on the ring of frames after the round's (``--adapt-frames`` on, as many as
the clip has, at least 3), :func:`egomotion.train.online.judge_probation`. The row says its verdict, and the pooled
line gives the figure with it too: a rolled-back condition counts with the old weights (which the vehicle would run
again after its next ring: an approximation, it drives that ring on the swapped ones).

``--conditions`` plays the clip under each of a set of exact conditions (``egomotion.data.conditions``: labels as
``Condition.label`` writes them, ``k2``, ``k1 mirrored``, ``k1 reversed``, ``k2 mirrored reversed``), the three
passes each, every condition with a fresh worker and round; without it the clip is played as recorded (``k1``).
Every condition must leave frames after the ring spanning the shortest segment (10 m), or the run stops before
driving, naming it. Printed: each condition's passes, then one row a condition (frames/s off and during the
round, the held-back loss old -> new, swapped or kept, t_rel of the drive and after the ring, before -> after, and
how many segments the frames after the ring hold) and the pooled line: the after-the-ring segments of all
conditions in one mean, and the worst condition, before and after (a kept round's condition counts with its old
weights, which the vehicle keeps).

t_rel (%) over devkit segments of 10-50 m starting every 10 frames of the drive (docs/benchmarks.md, "The clips").
The shipped model was trained on these clips (docs/model-card.md): pass ``--checkpoint`` for a model that has not
seen the clip.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from benchmarks.common import SHARED_DATA, format_table, machine_description, segment_step, write_json
from egomotion.data.conditions import Condition, ConditionError
from egomotion.evaluation.odometry import DEFAULT_LENGTHS

if TYPE_CHECKING:
    from egomotion.camera import Camera
    from egomotion.evaluation.odometry import OdometryMetrics

CLIPS = {"00": "kitti_odom_00_stereo_f000-099", "06": "kitti_odom_06_stereo_f000-050",
         "02": "kitti_odom_02_color_f000-019"}  # --clip: the shared stereo extracts with ground truth
CLIP = CLIPS["00"]
SIZE = (448, 128)
LENGTHS = DEFAULT_LENGTHS  # devkit segments of 10-50 m: the extracts are 28-84 m long
ADAPT_SETTINGS = ("adapt_frames", "adapt_held_back", "adapt_steps", "adapt_minutes", "adapt_cpu_share", "adapt_margin")
BENCH_DEFAULTS = {"adapt_steps": 40, "adapt_minutes": 4.0}  # one round in a few minutes of a loaded 2-core machine


@dataclass(frozen=True)
class PlayedClip:
    """A clip as the vehicle sends it: its label, the 448x128 camera and frames, and their ground truth."""

    label: str
    condition: Condition
    camera: Camera
    images: list[tuple[np.ndarray, np.ndarray]]
    gt: np.ndarray


def parse_conditions(text: str) -> list[Condition]:
    """``"k1,k1 reversed,k2 mirrored"`` -> the conditions (words as ``Condition.label`` writes them, any order
    after the frame step); ``ValueError`` naming the label for anything else, or for a repeated condition."""
    conditions = []
    for label in (part.strip() for part in text.split(",")):
        words = label.split()
        step = words[0][1:] if words and words[0].startswith("k") else ""
        rest = words[1:]
        if not step.isdigit() or int(step) < 1 or len(set(rest)) != len(rest) or \
                not set(rest) <= {"mirrored", "reversed"}:
            raise ValueError(f"condition {label!r}: write it as k<step> [mirrored] [reversed], e.g. 'k2 mirrored'")
        conditions.append(Condition(int(step), "mirrored" in rest, "reversed" in rest))
    repeated = sorted({c.label for c in conditions if conditions.count(c) > 1})
    if repeated:
        raise ValueError(f"conditions given twice: {', '.join(repeated)}")
    return conditions


def clip_root(clip: str, data: str | None = None) -> Path:
    """The KITTI root of ``--clip`` (``--data`` when given, else the shared extract); ``ValueError`` naming an
    unknown clip."""
    if clip not in CLIPS:
        raise ValueError(f"--clip must be one of {', '.join(CLIPS)}, got {clip!r}")
    return Path(data) if data is not None else SHARED_DATA / CLIPS[clip]


def load_clip(root: Path, frames: int, sequence_id: str = "00", condition: Condition = Condition(),
              workdir: Path | None = None) -> PlayedClip:
    """The clip's first ``frames`` frames played under ``condition`` (written under ``workdir`` unless it is the
    clip as recorded), resized to 448x128 (what a vehicle sending 448x128 sends), with their camera and poses."""
    from egomotion.data.conditions import apply_condition
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.images import resize

    sequence = open_kitti_sequence(root, sequence_id).truncated(frames)
    if condition != Condition():
        sequence = apply_condition(sequence, condition, workdir)
    images = [(resize(f.left, *SIZE), resize(f.right, *SIZE)) for f in (sequence.frame(i) for i in
                                                                         range(len(sequence)))]
    return PlayedClip(f"{sequence_id} {condition.label}", condition, sequence.camera.scaled(*SIZE), images,
                      np.asarray(sequence.gt_poses))


def check_ring(played: PlayedClip, adapt_frames: int) -> None:
    """``ConditionError`` when the frames after a ring of ``adapt_frames`` cannot be measured: fewer than two,
    or shorter than the shortest segment."""
    remainder = played.gt[adapt_frames:]
    moved = float(np.sum(np.linalg.norm(np.diff(remainder[:, :3, 3], axis=0), axis=1))) if len(remainder) > 1 \
        else 0.0
    if moved < LENGTHS[0]:
        raise ConditionError(f"{played.label} has {len(played.images)} frames: a ring of --adapt-frames "
                             f"{adapt_frames} leaves {len(remainder)} after it ({moved:.1f} m), shorter than the "
                             f"shortest segment ({LENGTHS[0]:.0f} m): lower --adapt-frames or play more frames")


def evaluate(gt: np.ndarray, poses: np.ndarray, frame_step: int, first: int = 0) -> OdometryMetrics:
    """The odometry metrics of the drive's frames from ``first`` on (segments every 10 frames of the drive)."""
    from egomotion.evaluation.odometry import evaluate_odometry

    return evaluate_odometry(gt[first:], poses[first:], lengths=LENGTHS, step=segment_step(frame_step))


def t_rel(gt: np.ndarray, poses: np.ndarray, first: int = 0, frame_step: int = 1) -> float | None:
    """t_rel (%) of the drive's frames from ``first`` on."""
    return evaluate(gt, poses, frame_step, first).t_rel_percent


def drive(worker_settings, estimator, endpoint: str, camera, images, until_adapted: bool = False,
          limit_s: float = 3600.0, before_leaving: Callable[[], None] | None = None) -> dict:
    """One worker, one vehicle in lockstep over ``images``; with ``until_adapted``, lap after lap until an answer
    reports the vehicle's adaptation round (or ``limit_s`` passed). ``before_leaving()`` runs before the vehicle
    goes (then the worker deletes its adapted weights). Returns the first lap's accumulated poses, every answer's
    (receive time, model_id, adaptation) and the worker's last status."""
    from clients.stream import VehicleClient
    from egomotion.settings.streaming import StreamSettings
    from worker.worker import Worker

    answers, poses = [], []
    deadline = time.perf_counter() + limit_s
    with Worker(worker_settings, estimator=estimator) as worker:
        with VehicleClient("bench-adapt", camera, StreamSettings(zenoh_connect=[endpoint],
                                                                 result_timeout_s=300)) as client:
            client.wait_for_worker(60)
            while not answers or (until_adapted and answers[-1][2] is None and time.perf_counter() < deadline):
                for left, right in images:
                    result = client.request(left, right)
                    answers.append((time.perf_counter(), result.header.model_id, result.adaptation))
                    if len(poses) < len(images):
                        pose = result.accumulated_pose
                        poses.append(np.eye(4) if pose is None else pose)
                    if until_adapted and result.adaptation is not None:
                        break
            if before_leaving is not None:
                before_leaving()
        status = worker.status()
    return {"poses": np.asarray(poses), "answers": answers, "status": status}


def frames_per_s(answers: list, start: float | None = None, end: float | None = None) -> float:
    """Answers per second between ``start`` and ``end`` (perf_counter; default: the whole pass but its first)."""
    times = [t for t, _, _ in answers[1:] if (start is None or t >= start) and (end is None or t <= end)]
    return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else float("nan")


def adapt_condition(played: PlayedClip, base: dict, adapt: dict, endpoint: str, folder: Path) -> dict:
    """The three passes over one played clip (the module doc): its figures, the after-the-ring metrics before and
    after under ``"metrics"``; ``"round": None`` when no round ended within the time limit."""
    from egomotion.settings.streaming import WorkerSettings
    from worker.worker import estimator_from_settings

    ring, step = adapt["adapt_frames"], played.condition.frame_step
    camera, images, gt = played.camera, played.images, played.gt
    off_settings = WorkerSettings(**base)
    on_settings = WorkerSettings(**base, **adapt, adapt_vehicles=True, adapt_dir=str(folder))
    estimator = estimator_from_settings(off_settings)  # a fresh one a condition: no state carried between them
    print(f"[{played.label}] [off] {len(images)} frames ...", file=sys.stderr, flush=True)
    off = drive(off_settings, estimator, endpoint, camera, images)
    print(f"[{played.label}] [on] laps until the round ends ...", file=sys.stderr, flush=True)
    kept = folder / "adapted.ckpt"  # the round's weights, taken before the vehicle leaves and they go

    def keep_weights() -> None:
        for path in folder.glob("*/model.ckpt"):
            shutil.copy(path, kept)

    limit_s = 180.0 * adapt["adapt_minutes"] + 600.0
    on = drive(on_settings, estimator, endpoint, camera, images, until_adapted=True, limit_s=limit_s,
               before_leaving=keep_weights)
    reported = [a for _, _, a in on["answers"] if a is not None]
    report = reported[0].model_dump() if reported else None
    if report is None:
        print(f"[{played.label}] no round ended within {limit_s:.0f} s", file=sys.stderr)
        return {"condition": played.label, "frames": len(images), "round": None}
    adapted = None
    print(f"[{played.label}] round: {report}", file=sys.stderr, flush=True)
    probation = None
    if report["outcome"] == "swapped":
        print(f"[{played.label}] [adapted] the round's weights ...", file=sys.stderr, flush=True)
        adapted_settings = WorkerSettings(**{**base, "checkpoint": str(kept)})
        adapted = drive(adapted_settings, estimator_from_settings(adapted_settings), endpoint, camera, images)
        assert {m for _, m, _ in adapted["answers"]} == {report["model_id"]}
        probation = judge_next_ring(played, ring, on_settings, str(estimator.frontend.checkpoint), str(kept))
        print(f"[{played.label}] probation: {probation}", file=sys.stderr, flush=True)

    # the round ran from the answer of frame ring-1 (its request) to the answer that reported it
    started = on["answers"][ring - 1][0]
    ended = next(t for t, _, a in on["answers"] if a is not None)
    before_after = {"before": evaluate(gt, off["poses"], step, ring)}
    before_after["after"] = before_after["before"] if adapted is None else evaluate(gt, adapted["poses"], step, ring)
    return {
        "condition": played.label, "frames": len(images),
        "frames_per_s": {"off": frames_per_s(off["answers"]), "on_before_round": frames_per_s(
            on["answers"][:ring]), "on_during_round": frames_per_s(on["answers"], started, ended)},
        "round": report, "round_wall_s": ended - started, "probation": probation,
        "segments_after_ring": before_after["before"].num_segments,
        "t_rel_percent": {
            "off": {"drive": t_rel(gt, off["poses"], frame_step=step),
                    "after_ring": before_after["before"].t_rel_percent},
            "adapted": None if adapted is None else {"drive": t_rel(gt, adapted["poses"], frame_step=step),
                                                     "after_ring": before_after["after"].t_rel_percent}},
        "metrics": before_after,
    }


def judge_next_ring(played: PlayedClip, ring: int, settings, previous: str, swapped: str) -> dict | None:
    """The probation of the swap on the frames after the round's ring (``ring`` to ``2 ring``, those the clip has;
    None when fewer than 3): ``{"verdict", "pose_previous", "pose_swapped", "frames": [first, last]}``, or the
    verdict None when the referee estimated none of the pairs."""
    from egomotion.estimator_options import EstimatorOptions
    from egomotion.models.checkpoint import read_header
    from egomotion.train.online import FrameRing, judge_probation
    from worker.adaptation import classical_referee

    window = played.images[ring:2 * ring]
    if len(window) < 3:
        return None

    def build(checkpoint: str):
        return EstimatorOptions.from_fields({**settings.model_dump(), "checkpoint": checkpoint}).build()

    grey = read_header(previous)["network"]["image_channels"] == 1  # the ring keeps what the model sees
    frames = FrameRing(len(window), SIZE, grey)
    for n, (left, right) in enumerate(window):
        frames.add(ring + n, left, right, played.camera)
    verdict = judge_probation(classical_referee(settings, build), previous, swapped, frames.snapshot())
    return {"verdict": None if verdict is None else verdict.verdict, "frames": [ring, ring + len(window) - 1],
            "pose_previous": None if verdict is None else verdict.pose_previous,
            "pose_swapped": None if verdict is None else verdict.pose_swapped}


def print_condition(figures: dict, weights: str, ring: int) -> None:
    """One condition's passes: frames/s of each, the round, t_rel before and after."""
    fps = figures["frames_per_s"]
    report = figures["round"]
    print(f"condition {figures['condition']} ({figures['frames']} frames)")
    print(format_table(["pass", "frames/s"], [["adaptation off", fps["off"]],
                                              ["on, before the round", fps["on_before_round"]],
                                              ["on, while the round runs", fps["on_during_round"]]]))
    print(f"round: {report['outcome']}, held-back photometric {report['photometric_before']} -> "
          f"{report['photometric_after']}, {report['steps']} steps, {report['seconds']:.1f} s "
          f"({figures['round_wall_s']:.1f} s until answered)")
    probation = figures.get("probation")
    if probation is not None:
        print(f"probation on f{probation['frames'][0]}-{probation['frames'][1]}: {probation['verdict']} (pose "
              f"disagreement {_number(probation['pose_previous'])} before the swap, "
              f"{_number(probation['pose_swapped'])} after)")
    rows = [[weights, figures["t_rel_percent"]["off"]["drive"], figures["t_rel_percent"]["off"]["after_ring"]]]
    if figures["t_rel_percent"]["adapted"] is not None:
        rows.append(["adapted", figures["t_rel_percent"]["adapted"]["drive"],
                     figures["t_rel_percent"]["adapted"]["after_ring"]])
    print(format_table(["weights", "t_rel % drive", f"t_rel % f{ring}-{figures['frames'] - 1}"], rows))


def _number(value: float | None) -> str:
    """``"7.62"``; ``-`` for a missing figure."""
    return "-" if value is None else f"{value:.2f}"


def _arrow(before: float | None, after: float | None) -> str:
    """``"7.62 -> 3.94"``."""
    return f"{_number(before)} -> {_number(after)}"


def summarise(results: Sequence[dict]) -> tuple[list[list], dict]:
    """One row a condition and the pooled figures (the after-the-ring segments of every condition with a round
    in one mean, and the worst condition, before and after; a kept round counts with its old weights)."""
    from benchmarks.wide_protocol import pool_conditions, worst_condition

    rows, done = [], [r for r in results if r["round"] is not None]
    for r in results:
        if r["round"] is None:
            rows.append([r["condition"], "-", "-", "no round ended", "-", "-", "-", "-", "-"])
            continue
        t, report = r["t_rel_percent"], r["round"]
        after = t["adapted"] or t["off"]
        probation = r.get("probation")
        rows.append([r["condition"], f"{r['frames_per_s']['off']:.1f}", f"{r['frames_per_s']['on_during_round']:.1f}",
                     f"{report['photometric_before']:.4f} -> {report['photometric_after']:.4f}", report["outcome"],
                     _arrow(t["off"]["drive"], after["drive"]), _arrow(t["off"]["after_ring"], after["after_ring"]),
                     r["segments_after_ring"], "-" if probation is None else str(probation["verdict"])])
    pooled = {}
    for side in ("before", "after", "with_probation"):
        per = {r["condition"]: r["metrics"][_side_of(r, side)] for r in done
               if r["metrics"][_side_of(r, side)].t_rel_percent is not None}
        worst = worst_condition({name: m.t_rel_percent for name, m in per.items()})
        pool = pool_conditions(per) if per else None
        pooled[side] = {"t_rel_percent": pool and pool.t_rel_percent, "segments": pool and pool.num_segments,
                        "conditions": len(per), "worst_condition": worst and worst[0],
                        "worst_t_rel_percent": worst and worst[1]}
    return rows, pooled


def _side_of(result: dict, side: str) -> str:
    """Which metrics of a condition count on ``side``: with probation, a rolled-back swap's are the old weights'."""
    if side != "with_probation":
        return side
    rolled_back = (result.get("probation") or {}).get("verdict") == "rolled_back"
    return "before" if rolled_back else "after"


def summary_text(rows: list[list], pooled: dict, ring: int) -> str:
    """The table of :func:`summarise`'s rows and its pooled line."""
    b, a, w = pooled["before"], pooled["after"], pooled["with_probation"]
    table = format_table(["condition", "frames/s off", "frames/s round", "held-back loss old -> new", "round",
                          "t_rel % drive", f"t_rel % f{ring}-end", "segments", "probation"], rows)
    return (f"{table}\npooled t_rel % f{ring}-end over {b['conditions']} conditions ({b['segments']} segments), "
            f"before -> after: {_arrow(b['t_rel_percent'], a['t_rel_percent'])}, with probation's rollbacks: "
            f"{_number(w['t_rel_percent'])}; worst condition before: "
            f"{b['worst_condition']} {_number(b['worst_t_rel_percent'])}, after: {a['worst_condition']} "
            f"{_number(a['worst_t_rel_percent'])}, with probation: {w['worst_condition']} "
            f"{_number(w['worst_t_rel_percent'])}")


def run(argv: list[str] | None = None) -> int:
    from egomotion.transport import start_router
    from benchmarks.stream import _free_endpoint
    from egomotion.settings.streaming import WorkerSettings

    args = parse_arguments(argv)
    conditions = parse_conditions(args.conditions) if args.conditions else [Condition()]
    adapt = {name: getattr(args, name) for name in ADAPT_SETTINGS}
    folder = Path(tempfile.mkdtemp(prefix="bench-adapt-"))
    try:
        # every condition written and checked before any drive: a bad one stops the run in seconds, not hours
        played = [load_clip(clip_root(args.clip, args.data), args.frames, args.clip, c, folder / f"clip-{n}")
                  for n, c in enumerate(conditions)]
        for p in played:
            check_ring(p, args.adapt_frames)
        endpoint = _free_endpoint()
        base = dict(zenoh_connect=[endpoint], worker_id="bench-adapt", frontend="learned",
                    checkpoint=args.checkpoint, behind_policy="queue", max_age_ms=0, max_queue=4)
        WorkerSettings(**base, **adapt, adapt_vehicles=True, adapt_dir=str(folder))  # bad ring settings: now
        weights = "shipped" if args.checkpoint is None else args.checkpoint
        results = []
        with start_router(endpoint):
            for n, p in enumerate(played):
                (folder / f"adapt-{n}").mkdir()
                results.append(adapt_condition(p, base, adapt, endpoint, folder / f"adapt-{n}"))
                if results[-1]["round"] is not None:
                    print_condition(results[-1], weights, args.adapt_frames)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    rows, pooled = summarise(results)
    print(f"machine: {machine_description()} (shared, noisy); weights {weights}; ring {args.adapt_frames} frames "
          f"({args.adapt_held_back} held back)")
    print(summary_text(rows, pooled, args.adapt_frames))
    if args.json:
        write_json(args.json, {"machine": machine_description(), "clip": CLIPS[args.clip], "data": args.data,
                               "size": "448x128", "settings": {**adapt, "checkpoint": args.checkpoint,
                                                               "frames": args.frames},
                               "conditions": [{k: v for k, v in r.items() if k != "metrics"} for r in results],
                               "pooled_after_ring": pooled})
    return 0 if all(r["round"] is not None for r in results) else 1


def parse_arguments(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line; the parser's error (exit 2) for an unknown clip or a malformed condition."""
    from egomotion.settings.streaming import WorkerSettings

    parser = argparse.ArgumentParser(prog="python -m benchmarks.stream_adapt", description=__doc__.splitlines()[0])
    parser.add_argument("--clip", choices=tuple(CLIPS), default="00",
                        help=f"the shared clip driven (default 00: {CLIP}); its sequence id names it")
    parser.add_argument("--data", default=None, help="KITTI root holding the clip (default: the shared extract)")
    parser.add_argument("--conditions", default=None,
                        help="comma-separated conditions to play the clip under, e.g. 'k1,k1 reversed,k1 mirrored,"
                             "k2' (default: the clip as recorded)")
    parser.add_argument("--frames", type=int, default=100, help="the clip's first frames, before any condition")
    for name in ADAPT_SETTINGS:  # the worker's settings, as flags (--adapt-frames ...)
        field = WorkerSettings.model_fields[name]
        default = BENCH_DEFAULTS.get(name, field.default)
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(field.default), default=default,
                            help=f"{field.description} (default {default})")
    parser.add_argument("--checkpoint", default=None, help="the model to start from (default: the shipped one)")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    if args.conditions is not None:
        try:
            parse_conditions(args.conditions)
        except ValueError as error:
            parser.error(f"--conditions: {error}")
    if args.frames < 2:
        parser.error(f"--frames must be >= 2, got {args.frames}")
    return args


if __name__ == "__main__":
    sys.exit(run())
