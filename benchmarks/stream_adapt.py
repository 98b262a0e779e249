"""Adaptation in streaming: what a worker that adapts its vehicle's model in the background (``adapt_vehicles``)
costs in frames/s, and what the swapped weights gain over the drive.

    python -m benchmarks.stream_adapt [--data DIR] [--frames 100] [--adapt-frames 48] [--adapt-held-back 8]
                                      [--adapt-steps 40] [--adapt-minutes 4] [--adapt-cpu-share 0.5]
                                      [--adapt-margin 0.02] [--checkpoint C] [--json OUT]

One vehicle (``VehicleClient``, lockstep: each frame sent when the previous answer came) drives KITTI 00 f0-99 of
the shared data at 448x128 through an embedded router to an in-process worker (learned front end, default
estimator settings, ``queue`` policy and no ``max_age_ms``, so every frame is estimated), three times:

1. **off**: adaptation off: frames/s, and t_rel over the drive and over its frames after the ring (from
   ``--adapt-frames`` on: frames no round trains or judges on);
2. **on**: adaptation on; once ``--adapt-frames`` frames were estimated the round starts (trained on the older
   frames, judged on the last ``--adapt-held-back`` pairs). The vehicle keeps driving, lap after lap of the clip (a
   lap's first pair jumps from its last frame: estimated like any other, in no figure), until the round ends:
   frames/s while the round ran, against the off pass;
3. **adapted**: adaptation off, the worker on the round's weights (when it swapped them): t_rel as in 1.

t_rel (%) over devkit segments of 10-50 m starting every 10 frames (docs/benchmarks.md, "The clips"). The shipped
model was trained on this clip (docs/model-card.md): pass ``--checkpoint`` for a model that has not seen it.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from benchmarks.common import SHARED_DATA, format_table, machine_description, write_json

CLIP = "kitti_odom_00_stereo_f000-099"
SIZE = (448, 128)
LENGTHS = (10.0, 20.0, 30.0, 40.0, 50.0)  # the extracts are 28-84 m long (benchmarks.odometry's segments)
ADAPT_SETTINGS = ("adapt_frames", "adapt_held_back", "adapt_steps", "adapt_minutes", "adapt_cpu_share", "adapt_margin")
BENCH_DEFAULTS = {"adapt_steps": 40, "adapt_minutes": 4.0}  # one round in a few minutes of a loaded 2-core machine


def load_clip(root: Path, frames: int):
    """The clip's camera at 448x128, its frames resized so (what a vehicle sending 448x128 sends) and its poses."""
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.images import resize

    sequence = open_kitti_sequence(root, "00").truncated(frames)
    frames = (sequence.frame(i) for i in range(len(sequence)))
    images = [(resize(f.left, *SIZE), resize(f.right, *SIZE)) for f in frames]
    return sequence.camera.scaled(*SIZE), images, sequence.gt_poses


def t_rel(gt: np.ndarray, poses: np.ndarray, first: int = 0) -> float | None:
    """t_rel (%) of the drive's frames from ``first`` on."""
    from egomotion.evaluation.odometry import evaluate_odometry

    return evaluate_odometry(gt[first:], poses[first:], lengths=LENGTHS).t_rel_percent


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


def run(argv: list[str] | None = None) -> int:
    from egomotion.settings.streaming import WorkerSettings
    from egomotion.transport import start_router
    from benchmarks.stream import _free_endpoint
    from worker.worker import estimator_from_settings

    parser = argparse.ArgumentParser(prog="python -m benchmarks.stream_adapt", description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(SHARED_DATA / CLIP), help=f"KITTI root (default: the shared {CLIP})")
    parser.add_argument("--frames", type=int, default=100)
    for name in ADAPT_SETTINGS:  # the worker's settings, as flags (--adapt-frames ...)
        field = WorkerSettings.model_fields[name]
        default = BENCH_DEFAULTS.get(name, field.default)
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(field.default), default=default,
                            help=f"{field.description} (default {default})")
    parser.add_argument("--checkpoint", default=None, help="the model to start from (default: the shipped one)")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)

    camera, images, gt = load_clip(Path(args.data), args.frames)
    folder = Path(tempfile.mkdtemp(prefix="bench-adapt-"))
    endpoint = _free_endpoint()
    base = dict(zenoh_connect=[endpoint], worker_id="bench-adapt", frontend="learned", checkpoint=args.checkpoint,
                behind_policy="queue", max_age_ms=0, max_queue=4)
    off_settings = WorkerSettings(**base)
    adapt = {name: getattr(args, name) for name in ADAPT_SETTINGS}
    on_settings = WorkerSettings(**base, **adapt, adapt_vehicles=True, adapt_dir=str(folder))
    estimator = estimator_from_settings(off_settings)

    with start_router(endpoint):
        print(f"[off] {len(images)} frames ...", file=sys.stderr, flush=True)
        off = drive(off_settings, estimator, endpoint, camera, images)
        print("[on] laps until the round ends ...", file=sys.stderr, flush=True)
        kept = folder / "adapted.ckpt"  # the round's weights, taken before the vehicle leaves and they go

        def keep_weights() -> None:
            for path in folder.glob("*/model.ckpt"):
                shutil.copy(path, kept)

        on = drive(on_settings, estimator, endpoint, camera, images, until_adapted=True,
                   limit_s=180.0 * args.adapt_minutes + 600.0, before_leaving=keep_weights)
        reported = [a for _, _, a in on["answers"] if a is not None]
        report = reported[0].model_dump() if reported else None
        if report is None:
            print(f"no round ended within {180.0 * args.adapt_minutes + 600.0:.0f} s", file=sys.stderr)
            return 1
        adapted = None
        print(f"round: {report}", file=sys.stderr, flush=True)
        if report["outcome"] == "swapped":
            print("[adapted] the round's weights ...", file=sys.stderr, flush=True)
            adapted_settings = WorkerSettings(**{**base, "checkpoint": str(kept)})
            adapted = drive(adapted_settings, estimator_from_settings(adapted_settings), endpoint, camera, images)
            assert {m for _, m, _ in adapted["answers"]} == {report["model_id"]}

    # the round ran from the answer of frame ring-1 (its request) to the answer that reported it
    started = on["answers"][args.adapt_frames - 1][0]
    ended = next(t for t, _, a in on["answers"] if a is not None)
    figures = {
        "machine": machine_description(), "clip": CLIP, "frames": len(images), "size": "448x128",
        "settings": {**adapt, "checkpoint": args.checkpoint},
        "frames_per_s": {"off": frames_per_s(off["answers"]), "on_before_round": frames_per_s(
            on["answers"][:args.adapt_frames]), "on_during_round": frames_per_s(on["answers"], started, ended)},
        "round": report, "round_wall_s": ended - started,
        "t_rel_percent": {
            "off": {"drive": t_rel(gt, off["poses"]), "after_ring": t_rel(gt, off["poses"], args.adapt_frames)},
            "adapted": None if adapted is None else {"drive": t_rel(gt, adapted["poses"]),
                                                     "after_ring": t_rel(gt, adapted["poses"], args.adapt_frames)}},
    }
    fps = figures["frames_per_s"]
    print(f"machine: {figures['machine']} (shared, noisy)")
    print(format_table(["pass", "frames/s"], [["adaptation off", fps["off"]],
                                              ["on, before the round", fps["on_before_round"]],
                                              ["on, while the round runs", fps["on_during_round"]]]))
    print(f"round: {report['outcome']}, held-back photometric {report['photometric_before']} -> "
          f"{report['photometric_after']}, {report['steps']} steps, {report['seconds']:.1f} s "
          f"({figures['round_wall_s']:.1f} s until answered)")
    rows = [["shipped" if args.checkpoint is None else args.checkpoint, figures["t_rel_percent"]["off"]["drive"],
             figures["t_rel_percent"]["off"]["after_ring"]]]
    if adapted is not None:
        rows.append(["adapted", figures["t_rel_percent"]["adapted"]["drive"],
                     figures["t_rel_percent"]["adapted"]["after_ring"]])
    print(format_table(["weights", "t_rel % drive", f"t_rel % f{args.adapt_frames}-{len(images) - 1}"], rows))
    if args.json:
        write_json(args.json, figures)
    return 0


if __name__ == "__main__":
    sys.exit(run())
