"""Odometry benchmark: the motion-field pipeline (classical front end, linear and exact) against the
textbook OpenCV stereo VO and ORB-SLAM3 stereo (``egomotion.baselines.orbslam3``, the ``baselines`` extra; median of
``ORB_RUNS`` runs by t_rel, it is multithreaded and not deterministic), on every KITTI stereo extract with ground
truth under ``../shared/data``.

    python -m benchmarks.odometry [--sizes 448x128,native] [--max-frames N] [--json OUT] [--data DIR]

Prints, per clip and processing size: t_rel (%, devkit segments of 10-50 m), r_rel (deg/100 m), CPU ms a frame
(user + system, all threads of the process and of the child processes that share its pairs),
ATE RMSE (m), throughput (frames/s end to end, images read from disk included) and the mean time per
stage (ms); then ours (exact) against the peer side by side with the ratio. Everything runs through
``egomotion.pipeline.run_sequence`` and ``egomotion.evaluation.odometry`` exactly as ``egomotion run`` does.

    python -m benchmarks.odometry --protocol wide [--sizes 448x128] [--clips 00,06] [--methods exact,peer]
                                  [--frame-steps 1,2,3] [--mirror both] [--direction both] [--synthetic turn,follow]
                                  [--orb-runs 1] [--json OUT]

``--protocol wide`` (``benchmarks.wide_protocol``): each clip at frame steps 1, 2, 3, mirrored and not, forwards
and backwards, plus the synthetic turn and follow scenes played the same ways; printed per size: each condition's
t_rel by method (ours exact, the OpenCV peer, ORB-SLAM3 where its wheel is installed) with ours over each peer,
then the pooled figure (all conditions' segments in one mean) and the worst condition.

``--methods learned`` (never in the default set) is the learned front end with the exact refinement, as
``egomotion run --frontend learned``: the shipped model, or ``--checkpoint CKPT`` (a leave-one-clip-out model with
``--clips`` naming the clip it left out).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from egomotion.evaluation.odometry import DEFAULT_LENGTHS
from egomotion.odometry import default_processes

from .common import (SHARED_DATA, StereoClip, cpu_seconds, discover_stereo_clips, format_table, machine_description,
                     segment_step, stage_means)
from .wide_protocol import add_arguments

LENGTHS = DEFAULT_LENGTHS  # devkit segments of 10-50 m: our extracts are 28-84 m long
METHODS = ("linear", "exact", "peer", "orbslam3", "learned")
DEFAULT_METHODS = ("linear", "exact", "peer", "orbslam3")  # the learned front end only when asked for
ORB_RUNS = 3  # ORB-SLAM3 runs a clip and size; the row is the median run by t_rel

# The project's targets for classical + exact (t_rel %, by KITTI sequence and size): reported, never tuned on.
TARGETS = {("06", "native"): 0.8, ("00", "native"): 2.5, ("06", "448x128"): 2.0, ("00", "448x128"): 4.0}
MIN_FPS = {"448x128": 40.0, "native": 8.0}


def build(method: str, size: str, blas_threads: int | None = 1, motion_prior: bool = True,
          checkpoint: str | None = None):
    """The estimator for a method, built exactly as the CLI builds it (same defaults; ``motion_prior=False`` as
    ``--no-motion-prior``; ``checkpoint``: the learned method's model, None for the shipped one)."""
    if method == "peer":
        from egomotion.baselines import OpenCVStereoVO, OpenCVVOConfig
        from egomotion.estimator_options import parse_size

        return OpenCVStereoVO(OpenCVVOConfig(size=parse_size(size)))
    from egomotion.estimator_options import EstimatorOptions

    return EstimatorOptions(frontend="learned" if method == "learned" else "classical", size=size,
                            linear_only=method == "linear", blas_threads=blas_threads, motion_prior=motion_prior,
                            checkpoint=checkpoint if method == "learned" else None).build()


def run_one(clip: StereoClip, size: str, method: str, max_frames: int | None, blas_threads: int | None = 1,
            processes: int = 1, frame_step: int = 1, motion_prior: bool = True, orb_runs: int = ORB_RUNS,
            keep_going: bool = False, checkpoint: str | None = None) -> dict:
    """One method on one clip at one size (its pairs shared by ``processes`` processes, as ``egomotion run
    --processes``; pairs ``frame_step`` frames apart, on top of the clip's own ``frame_step``): metrics,
    throughput and stage times. ``keep_going``: ORB-SLAM3 crashes are counted, not raised (``run_orbslam3``)."""
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.evaluation.odometry import evaluate_odometry
    from egomotion.pipeline import run_sequence

    if method == "orbslam3":
        return run_orbslam3(clip, size, max_frames, orb_runs, keep_going)
    sequence = open_kitti_sequence(clip.root, clip.sequence).truncated(max_frames)
    sequence = sequence.window(0, len(sequence), frame_step)
    estimator = build(method, size, blas_threads, motion_prior, checkpoint)
    with tempfile.TemporaryDirectory(prefix="bench-odometry-") as out:
        cpu_before = cpu_seconds()
        result = run_sequence(sequence, estimator, out, lengths=LENGTHS, overlays=0, plots=False,
                              processes=processes)
        cpu_s = cpu_seconds() - cpu_before  # all threads and processes: what the stages cost on the cores
    metrics, odometry = result.metrics or {}, None
    if sequence.gt_poses is not None:  # segments start every 10 frames of the drive (every 10/K pairs)
        gt = np.linalg.inv(sequence.gt_poses[0]) @ sequence.gt_poses
        step = segment_step(frame_step * clip.frame_step)
        odometry = evaluate_odometry(gt, result.poses, lengths=LENGTHS, step=step)
        metrics = {**metrics, **odometry.to_dict()}
    stages = stage_means(m.timings_ms for m in result.motions)
    return {
        "odometry": odometry, "poses": result.poses,  # for pooling the clips and benchmarks.scale; not in --json
        "clip": clip.name, "sequence": clip.sequence, "size": size, "method": method,
        "frames": len(sequence), "t_rel_percent": metrics.get("t_rel_percent"), "segments": metrics.get("num_segments"),
        "r_rel_deg_per_100m": metrics.get("r_rel_deg_per_100m"), "ate_rmse_m": metrics.get("ate_rmse_m"),
        "path_length_ratio": metrics.get("path_length_ratio"), "no_estimate_frames": metrics.get("no_estimate_frames"),
        "frames_per_second": len(result.motions) / result.wall_s if result.wall_s > 0 else None,
        "cpu_ms_per_frame": 1e3 * cpu_s / len(result.motions),
        "stage_ms": stages, "model_id": getattr(estimator.frontend, "model_id", ""),
    }


def run_orbslam3(clip: StereoClip, size: str, max_frames: int | None, runs: int = ORB_RUNS,
                 keep_going: bool = False) -> dict:
    """ORB-SLAM3 stereo on one clip at one size, ``runs`` times in child processes; the row of the median run by
    t_rel (all runs' t_rel in ``runs_t_rel_percent``). Frames/s is the paced feeding loop's (at most the drive's
    10 Hz, as upstream's stereo_kitti.cc), ``stage_ms`` the track call's own time, CPU ms all of ORB-SLAM3's
    threads over the loop (not the vocabulary loading). A run that crashes raises ``OrbSlamError``, unless
    ``keep_going``: then it is counted in ``failed_runs`` (its message in ``failures``) and the row is the median
    of the others, or a row without figures when every run failed."""
    from egomotion.baselines.orbslam3 import OrbSlamError, run_isolated
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.evaluation.odometry import evaluate_odometry

    sequence = open_kitti_sequence(clip.root, clip.sequence).truncated(max_frames)
    gt = np.linalg.inv(sequence.gt_poses[0]) @ sequence.gt_poses
    done, failures = [], []
    with tempfile.TemporaryDirectory(prefix="bench-orbslam3-") as out:
        for k in range(runs):
            try:
                run = run_isolated(clip.root, clip.sequence, size, Path(out) / f"run{k}", max_frames)
            except OrbSlamError as error:
                if not keep_going:
                    raise
                failures.append(str(error).replace(out, "<run folder>"))
                continue
            done.append((evaluate_odometry(gt, run.poses, lengths=LENGTHS, step=segment_step(clip.frame_step)), run))
    row = {"clip": clip.name, "sequence": clip.sequence, "size": size, "method": "orbslam3", "frames": len(sequence),
           "model_id": "orbslam3-stereo+orbvoc-kitti07", "failed_runs": len(failures), "failures": failures}
    if not done:
        return {**row, "odometry": None, "poses": None, "odometry_gt": gt, "t_rel_percent": None,
                "r_rel_deg_per_100m": None, "ate_rmse_m": None, "path_length_ratio": None,
                "no_estimate_frames": len(sequence), "frames_per_second": None, "cpu_ms_per_frame": None,
                "stage_ms": {}, "runs_t_rel_percent": []}
    done.sort(key=lambda pair: np.inf if pair[0].t_rel_percent is None else pair[0].t_rel_percent)
    odometry, run = done[len(done) // 2]
    metrics, summary = odometry.to_dict(), run.summary
    return {
        **row, "odometry": odometry, "poses": run.poses, "odometry_gt": gt,
        "t_rel_percent": metrics.get("t_rel_percent"), "segments": metrics.get("num_segments"),
        "r_rel_deg_per_100m": metrics.get("r_rel_deg_per_100m"), "ate_rmse_m": metrics.get("ate_rmse_m"),
        "path_length_ratio": metrics.get("path_length_ratio"), "no_estimate_frames": summary["untracked_frames"],
        "frames_per_second": summary["frames_per_second"], "cpu_ms_per_frame": summary["cpu_ms_per_frame"],
        "stage_ms": {"track": summary["track_ms_mean"], "total": summary["track_ms_mean"]},
        "runs_t_rel_percent": [m.t_rel_percent for m, _ in done],
    }


# evo's published ORB-SLAM2 stereo trajectory of all of KITTI 00 (shared data): the check on the ORB-SLAM3 rows
ORB_SLAM2_00 = Path("kitti_odom_metric_reference") / "evo_test_data" / "KITTI_00_ORB.txt"


def reference_table(results: list[dict], data_root: Path) -> str:
    """For each KITTI 00 clip with an orbslam3 row: evo's ORB-SLAM2 trajectory of the same frames (rebased to its
    first pose) on the same metric, beside ours ORB-SLAM3 at each size. Empty without the reference file."""
    from egomotion.evaluation.odometry import evaluate_odometry
    from egomotion.poses import read_kitti_poses

    path = Path(data_root) / ORB_SLAM2_00
    rows = []
    for r in results:
        if r["method"] != "orbslam3" or r["sequence"] != "00" or not path.is_file():
            continue
        gt = r["odometry_gt"]
        reference = read_kitti_poses(path)[: len(gt)]
        published = evaluate_odometry(gt, np.linalg.inv(reference[0]) @ reference, lengths=LENGTHS)
        rows.append([r["clip"], r["size"], r["t_rel_percent"], published.t_rel_percent,
                     r["t_rel_percent"] / published.t_rel_percent])
    if not rows:
        return ""
    return "\n\n" + format_table(["clip", "size", "orbslam3 t_rel %", "evo ORB-SLAM2 t_rel %", "ratio"], rows)


def _stage_text(stages: dict[str, float]) -> str:
    skip = {"total", "frontend_prep"}
    return " ".join(f"{k} {v:.1f}" for k, v in stages.items() if k not in skip)


def summary_tables(results: list[dict]) -> str:
    rows = [[r["clip"], r["size"], r["method"], r["t_rel_percent"], r["r_rel_deg_per_100m"], r["ate_rmse_m"],
             r["path_length_ratio"], r["frames_per_second"], r["cpu_ms_per_frame"], r["stage_ms"].get("total"), _stage_text(r["stage_ms"])]
            for r in results]
    main = format_table(["clip", "size", "method", "t_rel %", "r_rel deg/100m", "ATE m", "length ratio",
                         "frames/s", "CPU ms/frame", "ms/frame", "ms per stage"], rows)
    by_key = {(r["clip"], r["size"], r["method"]): r for r in results}
    compare = []
    for (clip, size, method), r in by_key.items():
        if method != "exact":
            continue
        peer = by_key.get((clip, size, "peer"))
        orb = by_key.get((clip, size, "orbslam3"))
        ours, theirs = r["t_rel_percent"], peer and peer["t_rel_percent"]
        ratio = ours / theirs if ours is not None and theirs else None
        orb_t_rel = orb and orb["t_rel_percent"]
        target = TARGETS.get((r["sequence"], size))
        fps_target = MIN_FPS.get(size)
        compare.append([clip, size, ours, theirs, ratio, "-" if ratio is None else ("yes" if ratio < 1 else "no"),
                        orb_t_rel, ours / orb_t_rel if ours is not None and orb_t_rel else None,
                        target, "-" if target is None or ours is None else ("met" if ours <= target else "missed"),
                        r["frames_per_second"], peer and peer["frames_per_second"],
                        "-" if fps_target is None else ("met" if (r["frames_per_second"] or 0) >= fps_target else "missed")])
    side = format_table(["clip", "size", "ours exact t_rel %", "peer t_rel %", "ours/peer", "beats peer",
                         "orbslam3 t_rel %", "ours/orbslam3", "target %", "accuracy", "ours frames/s",
                         "peer frames/s", "speed"], compare)
    return main + "\n\n" + side + "\n\n" + pooled_table(results)


def pooled_table(results: list[dict]) -> str:
    """t_rel / r_rel of every size and method over all clips pooled the devkit's way (all segments in one mean)."""
    from egomotion.evaluation.odometry import pool_sequences

    groups: dict[tuple[str, str], dict] = {}
    for r in results:
        if r.get("odometry") is not None:
            groups.setdefault((r["size"], r["method"]), {})[r["clip"]] = r["odometry"]
    rows = []
    for (size, method), per_clip in groups.items():
        pooled = pool_sequences(per_clip)
        rows.append([size, method, len(per_clip), pooled.t_rel_percent, pooled.r_rel_deg_per_100m])
    return format_table(["size", "method", "clips pooled", "t_rel %", "r_rel deg/100m"], rows)


def wide_tables(results: list[dict], methods: Sequence[str]) -> tuple[str, dict]:
    """The wide protocol's table a size (each condition's t_rel by method, ours/peer ratios, then the pooled
    figure and the worst condition of each method) and the same figures as a dict for ``--json``."""
    from .wide_protocol import pool_conditions, worst_condition

    shown = [m for m in methods if any(r["method"] == m for r in results)]
    text, summary = [], {}
    for size in dict.fromkeys(r["size"] for r in results):
        rows_of = [r for r in results if r["size"] == size]
        labels = list(dict.fromkeys(r["condition"] for r in rows_of))
        t_rel = {(r["condition"], r["method"]): r["t_rel_percent"] for r in rows_of}
        ours = "exact" if "exact" in shown else shown[0]
        peers = [m for m in shown if m != ours]
        header = ["condition", *(f"{m} t_rel %" for m in shown), *(f"{ours}/{p}" for p in peers)]
        rows = []
        for label in labels:
            mine = t_rel.get((label, ours))
            rows.append([label, *(t_rel.get((label, m)) for m in shown),
                         *(_ratio(mine, t_rel.get((label, p))) for p in peers)])
        summary[size] = {}
        pooled_row, worst_row, worst_name_row = ["pooled"], ["worst condition"], ["(which)"]
        missing_row = ["conditions without a figure"]
        # the peers compared on the same footing: only the conditions where every method has a figure
        common = [c for c in labels if all(t_rel.get((c, m)) is not None for m in shown)]
        common_row, common_worst_row = [f"pooled, the {len(common)} conditions all have"], ["worst of those"]
        for m in shown:
            per = {r["condition"]: r["odometry"] for r in rows_of if r["method"] == m and r["odometry"] is not None}
            pooled = pool_conditions(per) if per else None
            worst = worst_condition({r["condition"]: r["t_rel_percent"] for r in rows_of if r["method"] == m})
            summary[size][m] = {"pooled_t_rel_percent": pooled and pooled.t_rel_percent,
                                "pooled_r_rel_deg_per_100m": pooled and pooled.r_rel_deg_per_100m,
                                "pooled_segments": pooled and pooled.num_segments, "conditions": len(per),
                                "worst_condition": worst and worst[0], "worst_t_rel_percent": worst and worst[1],
                                "without_figure": [r["condition"] for r in rows_of
                                                   if r["method"] == m and r["t_rel_percent"] is None]}
            missing_row.append(len(summary[size][m]["without_figure"]))
            shared = pool_conditions({c: per[c] for c in common}) if common else None
            shared_worst = worst_condition({c: t_rel[(c, m)] for c in common})
            summary[size][m].update({"common_conditions": len(common),
                                     "common_pooled_t_rel_percent": shared and shared.t_rel_percent,
                                     "common_worst_condition": shared_worst and shared_worst[0],
                                     "common_worst_t_rel_percent": shared_worst and shared_worst[1]})
            common_row.append(shared and shared.t_rel_percent)
            common_worst_row.append(shared_worst and shared_worst[1])
            pooled_row.append(pooled and pooled.t_rel_percent)
            worst_row.append(worst and worst[1])
            worst_name_row.append(worst and worst[0])
        mine_pooled = summary[size][ours]["pooled_t_rel_percent"]
        mine_worst = summary[size][ours]["worst_t_rel_percent"]
        pooled_row += [_ratio(mine_pooled, summary[size][p]["pooled_t_rel_percent"]) for p in peers]
        worst_row += [_ratio(mine_worst, summary[size][p]["worst_t_rel_percent"]) for p in peers]
        worst_name_row += [None] * len(peers)
        missing_row += [None] * len(peers)
        for row, key in ((common_row, "common_pooled_t_rel_percent"), (common_worst_row, "common_worst_t_rel_percent")):
            row += [_ratio(summary[size][ours][key], summary[size][p][key]) for p in peers]
        extra = [common_row, common_worst_row] if len(common) < len(labels) else []
        text.append(f"wide protocol at {size}: {len(labels)} conditions\n"
                    + format_table(header, rows + [pooled_row, worst_row, worst_name_row, missing_row, *extra]))
    return "\n\n".join(text), summary


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def run_wide(args, methods: list[str], clips: list[StereoClip]) -> int:
    """``--protocol wide``: every condition of every clip (and of the synthetic scenes) at every size, by method."""
    from .wide_protocol import conditions_at, protocol_from_arguments

    try:
        conditions, scenes, street_seeds = protocol_from_arguments(args)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    sizes = [s.strip() for s in args.sizes.split(",") if s.strip()]
    print(f"wide protocol: {len(clips)} clip(s) and {len(scenes)} synthetic scene(s), {len(conditions)} conditions "
          f"each, sizes {', '.join(sizes)}, methods {', '.join(methods)}; segments "
          f"{', '.join(f'{v:g}' for v in LENGTHS)} m", file=sys.stderr)
    results = []
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-wide-") as work:
        for size in sizes:
            for wide in conditions_at(size, clips, scenes, conditions, Path(work), args.max_frames,
                                      args.synthetic_frames, street_seeds):
                for method in methods:
                    result = run_one(wide.clip, size, method, None, args.blas_threads or None, args.processes,
                                     motion_prior=args.motion_prior, orb_runs=args.orb_runs, keep_going=True,
                                     checkpoint=args.checkpoint)
                    result["condition"] = wide.label
                    results.append(result)
                    print(f"  {size} {wide.label} {method}: t_rel {result['t_rel_percent']}", file=sys.stderr,
                          flush=True)
    machine = (f"{machine_description()}, {args.processes} process(es) a run, motion prior "
               f"{'on' if args.motion_prior else 'off'}, ORB-SLAM3 median of {args.orb_runs} run(s)")
    table, summary = wide_tables(results, methods)
    print(table)
    print(f"\n{len(results)} runs in {time.perf_counter() - started:.0f} s on {machine}")
    if args.json:
        written = [{k: v for k, v in r.items() if k not in ("odometry", "poses", "odometry_gt")} for r in results]
        Path(args.json).write_text(json.dumps({"protocol": "wide", "machine": machine, "lengths_m": list(LENGTHS),
                                               "summary": summary, "results": written}, indent=2) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(SHARED_DATA), help="folder holding the KITTI-layout extracts")
    parser.add_argument("--sizes", default="448x128,native", help="comma-separated processing sizes")
    parser.add_argument("--methods", default=None,
                        help=f"subset of {','.join(METHODS)} (default: all but learned; orbslam3 where the "
                             f"baselines extra is installed)")
    parser.add_argument("--clips", default=None, help="only clips whose folder name contains one of these (comma-separated)")
    parser.add_argument("--max-frames", type=int, default=None, help="only the first N frames of each clip")
    parser.add_argument("--json", default=None, help="also write every figure to this JSON file")
    parser.add_argument("--blas-threads", type=int, default=1,
                        help="numpy BLAS threads of our pipeline (default 1, as EstimatorOptions; 0: the library's own)")
    parser.add_argument("--processes", type=int, default=default_processes(),
                        help="processes sharing each run's frame pairs, ours and the peer's alike, as `egomotion run "
                             "--processes` (default: one per core up to 8, here %(default)s; 1: threads only)")
    parser.add_argument("--frame-step", type=int, default=1,
                        help="pair every K-th frame (K times the motion a pair: a faster drive, for robustness)")
    parser.add_argument("--no-motion-prior", dest="motion_prior", action="store_false",
                        help="ours without the motion prior (every pair on its own; egomotion run --no-motion-prior)")
    parser.add_argument("--checkpoint", default=None, metavar="CKPT",
                        help="the learned method's model (default: the shipped one)")
    parser.add_argument("--orb-runs", type=int, default=ORB_RUNS,
                        help="ORB-SLAM3 runs a clip (or condition) and size; the row is the median by t_rel")
    add_arguments(parser)
    args = parser.parse_args(argv)
    if args.frame_step < 1:
        parser.error("--frame-step must be >= 1")
    if args.orb_runs < 1:
        parser.error("--orb-runs must be >= 1")
    if args.protocol == "wide" and args.frame_step != 1:
        parser.error("--protocol wide sets the frame steps itself: use --frame-steps, not --frame-step")

    sizes = [s.strip() for s in args.sizes.split(",") if s.strip()]
    from egomotion.baselines.orbslam3 import EXTRA_HINT, available

    default_methods = [m for m in DEFAULT_METHODS if args.protocol == "clips" or m != "linear"]
    methods = default_methods if args.methods is None else [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        parser.error(f"unknown methods {unknown}; choose from {', '.join(METHODS)}")
    if "orbslam3" in methods and not available():
        if args.methods is not None:
            parser.error(f"orbslam3 needs pyorbslam3, the baselines extra: {EXTRA_HINT}")
        print(f"orbslam3 skipped: pyorbslam3 is not installed ({EXTRA_HINT})", file=sys.stderr)
        methods.remove("orbslam3")
    if "orbslam3" in methods and args.frame_step != 1:  # the wide protocol's conditions carry their own times
        parser.error("orbslam3 runs every frame of a clip at the drive's rate: --frame-step must be 1 with it")
    clips = discover_stereo_clips(args.data)
    if args.clips:
        wanted = [w.strip() for w in args.clips.split(",") if w.strip()]
        clips = [c for c in clips if any(w in c.name for w in wanted)]
    if not clips and not (args.protocol == "wide" and args.synthetic.strip()):
        print(f"no KITTI stereo extract with ground truth under {args.data}", file=sys.stderr)
        return 1
    if args.protocol == "wide":
        return run_wide(args, methods, clips)

    print(f"odometry benchmark; segments {', '.join(f'{v:g}' for v in LENGTHS)} m", file=sys.stderr)
    results = []
    started = time.perf_counter()
    for clip in clips:
        for size in sizes:
            for method in methods:
                result = run_one(clip, size, method, args.max_frames, args.blas_threads or None, args.processes,
                                 args.frame_step, args.motion_prior, checkpoint=args.checkpoint)
                results.append(result)
                print(f"  {clip.name} {size} {method}: t_rel {result['t_rel_percent']}, "
                      f"{result['frames_per_second']:.1f} frames/s", file=sys.stderr, flush=True)
    machine = (f"{machine_description()}, {args.processes} process(es) a run, pairs {args.frame_step} frame(s) "
               f"apart, motion prior {'on' if args.motion_prior else 'off'}")  # after the builds (thread counts)
    print(summary_tables(results) + reference_table(results, Path(args.data)))
    print(f"\n{len(results)} runs in {time.perf_counter() - started:.0f} s on {machine}")
    if args.json:
        written = [{k: v for k, v in r.items() if k not in ("odometry", "poses", "odometry_gt")} for r in results]
        Path(args.json).write_text(json.dumps({"machine": machine, "lengths_m": list(LENGTHS),
                                               "results": written}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
