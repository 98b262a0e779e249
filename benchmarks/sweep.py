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

    python -m benchmarks.sweep --protocol wide --size 448x128,native --seeds 4 --set classical.border=40

``--seeds N`` runs every setting under RANSAC seeds 0..N-1: a condition's figure is its mean over the seeds, the
pooled figure pools every seed's segments, and a condition counts as worse only when its mean is more than 5 %
worse and the difference exceeds twice its standard error over the seeds (``benchmarks.wide_protocol.
SeededChange``). A change of seed alone moves some short, low-error conditions by more than 5 % (the defaults
against themselves are printed), so a single seed cannot tell such a condition's noise from a setting's effect.
``--json`` writes every condition's figure under every seed.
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
                     segment_step, write_json)
from .wide_protocol import MAX_WORSE, add_arguments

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
    parser.add_argument("--seeds", type=int, default=1,
                        help="--protocol wide: run every setting under RANSAC seeds 0..N-1 and judge each condition "
                             "on its mean, against the seeds' own spread")
    parser.add_argument("--json", default=None, help="--protocol wide: also write every condition's figures here")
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
    """``--protocol wide``: every combination of ``settings`` on every condition at every size of ``--size``, under
    each of ``--seeds`` RANSAC seeds."""
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.evaluation.odometry import evaluate_odometry

    from .wide_protocol import (conditions_at, keeps, pool_conditions, protocol_from_arguments, seeded_changes,
                                worst_change, worst_condition)

    try:
        conditions, scenes, street_seeds = protocol_from_arguments(args)
    except ValueError as error:
        parser.error(str(error))
    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    if args.seeds > 1 and any((group, field) == ("ransac", "seed") for group, field, _ in settings):
        parser.error("--seeds sets the RANSAC seed itself: leave ransac.seed out of --set")
    seeds = list(range(args.seeds))
    sizes = [s.strip() for s in args.size.split(",") if s.strip()]
    per_combo: list[tuple[str, dict[str, list[float | None]], object, dict[str, float]]] = []
    with tempfile.TemporaryDirectory(prefix="sweep-wide-") as work:
        played = []  # (size, label, sequence, gt, frame step)
        for size in sizes:
            for wide in conditions_at(size, clips, scenes, conditions, Path(work), args.max_frames,
                                      args.synthetic_frames, street_seeds):
                sequence = open_kitti_sequence(wide.clip.root, wide.clip.sequence)
                played.append((size, f"{size} {wide.label}", sequence, sequence.gt_poses, wide.condition.frame_step))
        if not played:
            print(f"no clip or synthetic scene to play (data {args.data})", file=sys.stderr)
            return 1
        for overrides in setting_overrides(settings):
            label = ", ".join(f"{g}.{f}={v!r}" for (g, f), v in overrides.items()) or "defaults"
            metrics, t_rel, stage_rows = {}, {}, []
            for seed in seeds:
                seeded = overrides if args.seeds == 1 else {**overrides, ("ransac", "seed"): seed}
                for size in sizes:
                    try:
                        estimator = build_estimator(size, seeded)
                    except (TypeError, ValueError) as error:
                        parser.error(str(error))
                    for played_size, name, sequence, gt, step in played:
                        if played_size != size:
                            continue
                        frames = [sequence.frame(i) for i in range(len(sequence))]
                        poses, stages = run_clip(estimator, sequence, frames)
                        metrics[(name, seed)] = evaluate_odometry(gt, poses, lengths=LENGTHS, step=segment_step(step))
                        t_rel.setdefault(name, []).append(metrics[(name, seed)].t_rel_percent)
                        stage_rows.append(stages)
            pooled = pool_conditions(metrics)
            cpu = float(np.mean([s.get("cpu", 0.0) for s in stage_rows]))
            per_combo.append((label, t_rel, pooled, {"cpu": cpu}))
            print(f"  {label}: pooled t_rel {pooled.t_rel_percent:.3f} %", file=sys.stderr, flush=True)
    base_label, base_t_rel, base_pooled, _ = per_combo[0]
    rows, report = [], {"sizes": sizes, "seeds": seeds, "machine": machine_description(), "settings": []}
    for label, t_rel, pooled, extra in per_combo:
        means = {name: mean_of(values) for name, values in t_rel.items()}
        worst = worst_condition(means)
        if args.seeds == 1:
            base_means = mean_dict(base_t_rel)
            change = worst_change(means, base_means)
            worse = sum(value / base_means[name] > MAX_WORSE for name, value in means.items()
                        if value is not None and base_means.get(name))
            kept = keeps(pooled.t_rel_percent, base_pooled.t_rel_percent, change)
        else:
            changes = seeded_changes(t_rel, base_t_rel)
            most = max(changes.items(), key=lambda item: item[1].ratio) if changes else None
            change = most and (most[0], most[1].ratio)
            worse = sum(c.clearly_worse for c in changes.values())
            kept = (change is not None and pooled.t_rel_percent is not None and base_pooled.t_rel_percent is not None
                    and pooled.t_rel_percent < base_pooled.t_rel_percent and worse == 0)
        base = label == base_label
        rows.append([label, pooled.t_rel_percent, pooled.r_rel_deg_per_100m, worst and worst[1], worst and worst[0],
                     None if base else change and change[1], None if base else change and change[0],
                     None if base else worse, "-" if base else ("keep" if kept else "reject"), extra["cpu"]])
        report["settings"].append({"setting": label, "pooled_t_rel_percent": pooled.t_rel_percent,
                                   "pooled_r_rel_deg_per_100m": pooled.r_rel_deg_per_100m, "t_rel_percent": t_rel,
                                   "verdict": "-" if base else ("keep" if kept else "reject"), "cpu_ms": extra["cpu"]})
    rule = ("pooled improves, no condition > 5 % worse" if args.seeds == 1 else
            f"pooled (all {args.seeds} seeds) improves, no condition's seed mean > 5 % worse by more than twice "
            "its standard error")
    print(f"wide-protocol sweep at {', '.join(sizes)}: {len(base_t_rel)} conditions x {args.seeds} RANSAC seed(s), "
          f"on {machine_description()}; segments {', '.join(f'{v:g}' for v in LENGTHS)} m; rule: {rule}")
    print(format_table(["setting", "pooled t_rel %", "pooled r_rel", "worst t_rel %", "worst condition",
                        "most worse (x defaults)", "where", "conditions worse", "verdict", "CPU ms a pair"], rows))
    if args.seeds > 1:
        print_seed_noise(base_t_rel)
    print()
    print(format_table(["condition", *(label for label, *_ in per_combo)],
                       [[name, *(mean_of(t_rel.get(name, [None])) for _, t_rel, *_ in per_combo)]
                        for name in base_t_rel]))
    if args.json:
        write_json(args.json, report)
    return 0


def mean_of(values: list[float | None]) -> float | None:
    """The mean of a condition's figures over the seeds; None when a seed has none."""
    return None if not values or any(v is None for v in values) else float(np.mean(values))


def mean_dict(t_rel: dict[str, list[float | None]]) -> dict[str, float | None]:
    """Each condition's :func:`mean_of`."""
    return {name: mean_of(values) for name, values in t_rel.items()}


def print_seed_noise(base_t_rel: dict[str, list[float | None]]) -> None:
    """What a change of RANSAC seed alone does to the defaults: how many conditions the single-seed rule would call
    more than 5 % worse, each seed against seed 0, and the largest ratio."""
    first = {name: values[0] for name, values in base_t_rel.items()}
    for index in range(1, max(len(v) for v in base_t_rel.values())):
        other = {name: values[index] for name, values in base_t_rel.items() if len(values) > index}
        ratios = [other[n] / first[n] for n in other if other[n] is not None and first.get(n)]
        if ratios:
            print(f"the defaults, RANSAC seed {index} against seed 0: {sum(r > MAX_WORSE for r in ratios)} of "
                  f"{len(ratios)} conditions more than 5 % worse, at most {max(ratios):.2f}x")


if __name__ == "__main__":
    raise SystemExit(main())
