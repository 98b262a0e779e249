"""Parameter sweep: t_rel of classical + exact on every KITTI stereo extract, per clip and pooled, for
variations of one or more settings; the tool behind the tuning log in ``docs/benchmarks.md``.

    python -m benchmarks.sweep --size 448x128 --set classical.dis_patch_stride=4,6,8
    python -m benchmarks.sweep --size native --set exact.reselect_rounds=1,2 --set classical.border=30,60

Each ``--set GROUP.FIELD=V1,V2,...`` names a field of ``ClassicalConfig`` (``classical``),
``ExactRefinementConfig`` (``exact``), ``RansacConfig`` (``ransac``) or ``EstimatorConfig`` (``estimator``);
every combination is run (the defaults first). Frames are decoded once per clip and reused, so the
per-stage times (medians, ms) compare settings, not disk reads. Choose settings on the pooled figure
(all segments of all clips in one mean, as the devkit pools sequences), never on one clip.

    python -m benchmarks.sweep --protocol wide --size 448x128,native --set classical.disparity_max_width=None

``--protocol wide`` runs every setting on the wide protocol's conditions (``benchmarks.wide_protocol``: each clip at
frame steps 1, 2, 3, mirrored and not, forwards and backwards, plus the synthetic turn and follow scenes) at each
size given, and prints per setting the pooled t_rel, the worst condition, the condition that got most worse
against the defaults (ratio) and whether the setting passes the protocol's rule (the pooled figure improves and no
condition gets more than 5 % worse), then every condition's t_rel by setting. Frames are read from disk for each
run there (the conditions are too many to keep decoded).
"""
from __future__ import annotations

import argparse
import ast
import itertools
import sys
import tempfile
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from egomotion.evaluation.odometry import DEFAULT_LENGTHS

from .common import (SHARED_DATA, cpu_seconds, discover_stereo_clips, format_table, guided_motions, machine_description,
                     segment_step)
from .wide_protocol import add_arguments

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


def setting_overrides(settings: list[tuple[str, str, list]]) -> list[dict[tuple[str, str], object]]:
    """The overrides ((group, field) -> value) of every run of ``settings`` (:func:`parse_setting`'s): none, the
    defaults, first; then each combination of the settings' values."""
    keys = [(group, field) for group, field, _ in settings]
    combos = itertools.product(*(values for _, _, values in settings)) if settings else ()
    return [{}] + [dict(zip(keys, combo)) for combo in combos]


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
    add_arguments(parser)
    parser.add_argument("--clips", default=None,
                        help="only clips whose folder name contains one of these (comma-separated)")
    args = parser.parse_args(argv)
    if args.frame_step < 1:
        parser.error("--frame-step must be >= 1")
    if args.protocol == "wide" and args.frame_step != 1:
        parser.error("--protocol wide sets the frame steps itself: use --frame-steps, not --frame-step")

    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.evaluation.odometry import evaluate_odometry, pool_sequences

    try:
        settings = [parse_setting(s) for s in args.set]
    except ValueError as error:
        parser.error(str(error))
    clips = discover_stereo_clips(args.data)
    if args.clips:
        wanted = [w.strip() for w in args.clips.split(",") if w.strip()]
        clips = [c for c in clips if any(w in c.name for w in wanted)]
    if args.protocol == "wide":
        return sweep_wide(args, settings, clips, parser)
    if not clips:
        print(f"no KITTI stereo extract with ground truth under {args.data}", file=sys.stderr)
        return 1
    loaded = []
    for clip in clips:
        sequence = open_kitti_sequence(clip.root, clip.sequence).truncated(args.max_frames)
        sequence = sequence.window(0, len(sequence), args.frame_step)
        gt = np.linalg.inv(sequence.gt_poses[0]) @ sequence.gt_poses
        loaded.append((clip, sequence, [sequence.frame(i) for i in range(len(sequence))], gt))

    rows = []
    for overrides in setting_overrides(settings):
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


def sweep_wide(args, settings: list[tuple[str, str, list]], clips: list, parser: argparse.ArgumentParser) -> int:
    """``--protocol wide``: every combination of ``settings`` on every condition at every size of ``--size``."""
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.evaluation.odometry import evaluate_odometry

    from .wide_protocol import (conditions_at, keeps, pool_conditions, protocol_from_arguments, worst_change,
                                worst_condition)

    try:
        conditions, scenes = protocol_from_arguments(args)
    except ValueError as error:
        parser.error(str(error))
    sizes = [s.strip() for s in args.size.split(",") if s.strip()]
    per_combo: list[tuple[str, dict[str, float | None], object, dict[str, float]]] = []
    with tempfile.TemporaryDirectory(prefix="sweep-wide-") as work:
        played = []  # (size, label, sequence, gt, frame step)
        for size in sizes:
            for wide in conditions_at(size, clips, scenes, conditions, Path(work), args.max_frames,
                                      args.synthetic_frames):
                sequence = open_kitti_sequence(wide.clip.root, wide.clip.sequence)
                played.append((size, f"{size} {wide.label}", sequence, sequence.gt_poses, wide.condition.frame_step))
        if not played:
            print(f"no clip or synthetic scene to play (data {args.data})", file=sys.stderr)
            return 1
        for overrides in setting_overrides(settings):
            label = ", ".join(f"{g}.{f}={v!r}" for (g, f), v in overrides.items()) or "defaults"
            metrics, t_rel, stage_rows = {}, {}, []
            for size in sizes:
                try:
                    estimator = build_estimator(size, overrides)
                except (TypeError, ValueError) as error:
                    parser.error(str(error))
                for played_size, name, sequence, gt, step in played:
                    if played_size != size:
                        continue
                    frames = [sequence.frame(i) for i in range(len(sequence))]
                    poses, stages = run_clip(estimator, sequence, frames)
                    metrics[name] = evaluate_odometry(gt, poses, lengths=LENGTHS, step=segment_step(step))
                    t_rel[name] = metrics[name].t_rel_percent
                    stage_rows.append(stages)
            pooled = pool_conditions(metrics)
            cpu = float(np.mean([s.get("cpu", 0.0) for s in stage_rows]))
            per_combo.append((label, t_rel, pooled, {"cpu": cpu}))
            print(f"  {label}: pooled t_rel {pooled.t_rel_percent:.3f} %", file=sys.stderr, flush=True)
    base_label, base_t_rel, base_pooled, _ = per_combo[0]
    rows = []
    for label, t_rel, pooled, extra in per_combo:
        worst = worst_condition(t_rel)
        change = worst_change(t_rel, base_t_rel)
        verdict = "-" if label == base_label else ("keep" if keeps(pooled.t_rel_percent, base_pooled.t_rel_percent,
                                                                    change) else "reject")
        rows.append([label, pooled.t_rel_percent, pooled.r_rel_deg_per_100m, worst and worst[1], worst and worst[0],
                     None if label == base_label else change and change[1],
                     None if label == base_label else change and change[0], verdict, extra["cpu"]])
    print(f"wide-protocol sweep at {', '.join(sizes)}: {len(base_t_rel)} conditions, on {machine_description()}; "
          f"segments {', '.join(f'{v:g}' for v in LENGTHS)} m; rule: pooled improves, no condition > 5 % worse")
    print(format_table(["setting", "pooled t_rel %", "pooled r_rel", "worst t_rel %", "worst condition",
                        "most worse (x defaults)", "where", "verdict", "CPU ms a pair"], rows))
    print()
    print(format_table(["condition", *(label for label, *_ in per_combo)],
                       [[name, *(t_rel.get(name) for _, t_rel, *_ in per_combo)] for name in base_t_rel]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
