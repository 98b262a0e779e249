"""Parameter sweep: t_rel of classical + exact on every KITTI stereo extract, per clip and pooled, for
variations of one or more settings; the tool behind the tuning log in ``docs/benchmarks.md``.

    python -m benchmarks.sweep --size 448x128 --set classical.dis_patch_stride=4,6,8
    python -m benchmarks.sweep --size native --set exact.reselect_rounds=1,2 --set classical.border=30,60

Each ``--set GROUP.FIELD=V1,V2,...`` names a field of ``ClassicalConfig`` (``classical``),
``ExactRefinementConfig`` (``exact``), ``RansacConfig`` (``ransac``) or ``EstimatorConfig`` (``estimator``);
every combination is run (the defaults first). Frames are decoded once per clip and reused, so the
per-stage times (medians, ms) compare settings, not disk reads. Choose settings on the pooled figure
(all segments of all clips in one mean, as the devkit pools sequences), never on one clip.
"""
from __future__ import annotations

import argparse
import ast
import itertools
import sys
from dataclasses import fields, replace

import numpy as np

from egomotion.evaluation.odometry import DEFAULT_LENGTHS

from .common import (SHARED_DATA, cpu_seconds, discover_stereo_clips, format_table, guided_motions, machine_description,
                     segment_step)

LENGTHS = DEFAULT_LENGTHS  # devkit segments of 10-50 m: our extracts are 28-84 m long
GROUPS = ("classical", "exact", "ransac", "estimator")


def parse_setting(text: str) -> tuple[str, str, list]:
    """``"classical.border=30,60"`` -> ("classical", "border", [30, 60]); values are Python literals
    (``None``, numbers, quoted or bare strings)."""
    try:
        name, values = text.split("=", 1)
        group, field = name.split(".", 1)
    except ValueError:
        raise ValueError(f"--set wants GROUP.FIELD=V1,V2 (GROUP one of {', '.join(GROUPS)}), got {text!r}") from None
    if group not in GROUPS:
        raise ValueError(f"unknown group {group!r} in {text!r}; choose one of {', '.join(GROUPS)}")

    def literal(value: str):
        try:
            return ast.literal_eval(value)
        except (ValueError, SyntaxError):
            return value  # a bare string such as 'huber'

    return group, field, [literal(v.strip()) for v in values.split(",")]


def build_estimator(size: str, overrides: dict[tuple[str, str], object]):
    """classical + exact with the CLI's defaults, then ``overrides`` ((group, field) -> value)."""
    from egomotion.estimator import Estimator
    from egomotion.estimator_options import EstimatorOptions
    from egomotion.frontends.classical import ClassicalConfig, ClassicalFrontend

    base = EstimatorOptions(frontend="classical", size=size).build()
    by_group: dict[str, dict] = {g: {} for g in GROUPS}
    for (group, field), value in overrides.items():
        by_group[group][field] = value
    config = base.config
    known = {"classical": ClassicalConfig, "exact": type(config.exact), "ransac": type(config.ransac),
             "estimator": type(config)}
    for group, values in by_group.items():
        names = {f.name for f in fields(known[group])}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"{group} has no field(s) {unknown}; fields: {', '.join(sorted(names))}")
    config = replace(config, exact=replace(config.exact, **by_group["exact"]),
                     ransac=replace(config.ransac, **by_group["ransac"]), **by_group["estimator"])
    return Estimator(ClassicalFrontend(**by_group["classical"]), config)


def run_clip(estimator, sequence, frames) -> tuple[np.ndarray, dict[str, float]]:
    """Poses (first = identity) and the median time per stage over the clip, with ``cpu`` the CPU ms a pair (all
    threads: what the machine's load does to wall time does not enter it)."""
    from egomotion.poses import accumulate

    cpu_before = cpu_seconds()
    motions = guided_motions(estimator, frames, sequence.camera, [frame.index for frame in frames])
    cpu_ms = (cpu_seconds() - cpu_before) * 1e3 / max(len(motions), 1)
    stages = sorted({k for m in motions for k in m.timings_ms})
    medians = {k: float(np.median([m.timings_ms[k] for m in motions if k in m.timings_ms])) for k in stages}
    return accumulate([m.pose for m in motions]), {**medians, "cpu": cpu_ms}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(SHARED_DATA), help="folder holding the KITTI-layout extracts")
    parser.add_argument("--size", default="448x128", help="processing size: WIDTHxHEIGHT or native")
    parser.add_argument("--set", action="append", default=[], metavar="GROUP.FIELD=V1,V2",
                        help="values to sweep (repeatable; every combination runs)")
    parser.add_argument("--max-frames", type=int, default=None, help="only the first N frames of each clip")
    parser.add_argument("--frame-step", type=int, default=1,
                        help="pair every K-th frame (K times the motion a pair: a faster drive; segments start "
                             "every 10/K pairs)")
    args = parser.parse_args(argv)
    if args.frame_step < 1:
        parser.error("--frame-step must be >= 1")

    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.evaluation.odometry import evaluate_odometry, pool_sequences

    try:
        settings = [parse_setting(s) for s in args.set]
    except ValueError as error:
        parser.error(str(error))
    clips = discover_stereo_clips(args.data)
    if not clips:
        print(f"no KITTI stereo extract with ground truth under {args.data}", file=sys.stderr)
        return 1
    loaded = []
    for clip in clips:
        sequence = open_kitti_sequence(clip.root, clip.sequence).truncated(args.max_frames)
        sequence = sequence.window(0, len(sequence), args.frame_step)
        gt = np.linalg.inv(sequence.gt_poses[0]) @ sequence.gt_poses
        loaded.append((clip, sequence, [sequence.frame(i) for i in range(len(sequence))], gt))

    keys = [(g, f) for g, f, _ in settings]
    combos = [()] + list(itertools.product(*(values for _, _, values in settings))) if settings else [()]
    rows = []
    for combo in combos:
        overrides = dict(zip(keys, combo))
        try:
            estimator = build_estimator(args.size, overrides)
        except (TypeError, ValueError) as error:
            parser.error(str(error))
        per_clip, stage_rows = {}, []
        for clip, sequence, frames, gt in loaded:
            poses, stages = run_clip(estimator, sequence, frames)
            per_clip[clip.name] = evaluate_odometry(gt, poses, lengths=LENGTHS, step=segment_step(args.frame_step))
            stage_rows.append(stages)
        pooled = pool_sequences(per_clip)
        label = ", ".join(f"{g}.{f}={v!r}" for (g, f), v in overrides.items()) or "defaults"
        stage_ms = {k: float(np.mean([s.get(k, 0.0) for s in stage_rows])) for k in set().union(*stage_rows)}
        rows.append([label, *(per_clip[c.name].t_rel_percent for c, *_ in loaded), pooled.t_rel_percent,
                     pooled.r_rel_deg_per_100m, stage_ms.get("flow"), stage_ms.get("ransac"),
                     stage_ms.get("exact"), stage_ms.get("total"), stage_ms.get("cpu"), stage_ms.get("window")])
        print(f"  {label}: pooled t_rel {pooled.t_rel_percent:.3f} %", file=sys.stderr, flush=True)
    header = ["setting", *(f"{c.sequence} t_rel %" for c, *_ in loaded), "pooled t_rel %", "pooled r_rel",
              "flow ms", "ransac ms", "exact ms", "total ms", "CPU ms a pair", "window ms"]
    print(f"sweep at {args.size}, pairs {args.frame_step} frame(s) apart, on {machine_description()}; segments "
          f"{', '.join(f'{v:g}' for v in LENGTHS)} m")
    print(format_table(header, rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
