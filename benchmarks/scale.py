"""Scale benchmark: how long each method's path is against the ground truth's on every KITTI stereo extract, and
what one step-length factor for all clips (a global scale correction, the same for every clip) would do to t_rel.

Why: on our extracts t_rel is mostly the scale (docs/benchmarks.md, "What limits the accuracy"). If the clips
need opposite corrections, no setting of a stereo method can meet every clip's t_rel target at once without being
tuned to one clip; this prints the evidence. The factor scales every estimated step's translation (rotations
kept), which is what a change of the baseline, the focal length or a relative disparity bias would do.

    python -m benchmarks.scale [--sizes 448x128,native] [--factors 0.99,0.995,1,1.005] [--skip-first 15] [--no-orbslam3]

``--skip-first N`` adds the length ratio from frame N on (KITTI 00's first frames are 10-20 % short against its
ground truth for every method, which hides the rest of the clip's scale in the whole-clip ratio). ORB-SLAM3
(the ``baselines`` extra, median run of 3 as in benchmarks.odometry) joins the length ratios where it is installed:
whether its scale, too, differs between the clips and between the sizes.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from .common import SHARED_DATA, discover_stereo_clips, format_table, machine_description
from .odometry import LENGTHS, TARGETS, run_one

DEFAULT_FACTORS = "0.985,0.99,0.993,0.995,0.997,1,1.003,1.005"


def scaled_steps(poses: np.ndarray, factor: float) -> np.ndarray:
    """``poses`` (absolute, first = identity) with every relative step's translation times ``factor``."""
    from egomotion.poses import accumulate, relative_poses

    steps = relative_poses(poses).copy()
    steps[:, :3, 3] *= factor
    return accumulate(list(steps))


def _count(flags: list[bool]) -> str:
    return "all" if all(flags) else f"{sum(flags)} of {len(flags)}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(SHARED_DATA), help="folder holding the KITTI-layout extracts")
    parser.add_argument("--sizes", default="448x128,native", help="comma-separated processing sizes")
    parser.add_argument("--factors", default=DEFAULT_FACTORS, help="comma-separated step-length factors for ours")
    parser.add_argument("--skip-first", type=int, default=15, help="also give the length ratio from this frame on")
    parser.add_argument("--processes", type=int, default=None, help="as benchmarks.odometry (default: one per core)")
    parser.add_argument("--no-orbslam3", action="store_true", help="leave ORB-SLAM3 out even where installed")
    args = parser.parse_args(argv)
    from egomotion.baselines.orbslam3 import available
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.evaluation.odometry import evaluate_odometry

    sizes = [s.strip() for s in args.sizes.split(",") if s.strip()]
    factors = [float(f) for f in args.factors.split(",") if f.strip()]
    clips = discover_stereo_clips(args.data)
    if not clips:
        print(f"no KITTI stereo extract with ground truth under {args.data}", file=sys.stderr)
        return 1
    from egomotion.odometry import default_processes

    processes = args.processes or default_processes()
    methods = ("peer", "exact") + (("orbslam3",) if available() and not args.no_orbslam3 else ())
    ratio_rows, sweep_rows = [], []
    for size in sizes:
        per_factor: dict[float, list] = {f: [] for f in factors}  # t_rel of each clip
        met: dict[float, list] = {f: [] for f in factors}  # whether it meets the clip's target
        beats: dict[float, list] = {f: [] for f in factors}  # whether it beats the peer's t_rel on the clip
        peer_t_rel: dict[str, float] = {}
        for clip in clips:
            sequence = open_kitti_sequence(clip.root, clip.sequence)
            gt = np.linalg.inv(sequence.gt_poses[0]) @ sequence.gt_poses
            later = np.arange(args.skip_first, len(gt))  # the same metric over the frames from skip_first on
            for method in methods:
                result = run_one(clip, size, method, None, processes=processes)
                later_ratio = evaluate_odometry(gt, result["poses"][later], lengths=LENGTHS,
                                                est_frames=later).path_length_ratio
                ratio_rows.append([clip.name, size, {"exact": "ours"}.get(method, method), result["t_rel_percent"],
                                   result["path_length_ratio"], later_ratio])
                if method == "peer":
                    peer_t_rel[clip.name] = result["t_rel_percent"]
                if method != "exact":  # the factors scale ours only
                    continue
                for factor in factors:
                    t_rel = evaluate_odometry(gt, scaled_steps(result["poses"], factor), lengths=LENGTHS).t_rel_percent
                    target = TARGETS.get((clip.sequence, size))
                    per_factor[factor].append(t_rel)
                    beats[factor].append(t_rel < peer_t_rel[clip.name])
                    if target is not None:
                        met[factor].append(t_rel <= target)
        sweep_rows += [[size, factor, *per_factor[factor], _count(met[factor]), _count(beats[factor])]
                       for factor in factors]
    print(format_table(["clip", "size", "method", "t_rel %", "length ratio",
                        f"length ratio from frame {args.skip_first}"], ratio_rows))
    print()
    print(format_table(["size", "ours, step lengths x", *[f"{clip.sequence} t_rel %" for clip in clips],
                        "clip targets met", "clips where ours beats the peer"], sweep_rows))
    print(f"\non {machine_description()}; targets as benchmarks.odometry's")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
