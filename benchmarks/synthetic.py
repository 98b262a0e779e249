"""Odometry on synthetic streets with exact calibration and ground truth: ours (with and without the motion
prior) against the OpenCV KLT+PnP peer.

    python -m benchmarks.synthetic [--seeds 0,1,2] [--frames 31] [--frame-steps 1,2] [--size 448x128]
                                   [--scene street|turn|follow] [--render-size WIDTHxHEIGHT]

KITTI's t_rel mixes the estimator's errors with each sequence's calibration and ground-truth scale (docs/benchmarks.md,
"What limits the accuracy"); on the renders of ``egomotion.data.synthetic`` (a KITTI-like street, ~1 m a frame, a
moving van) the camera is exactly known, so a scale bias here is the estimator's own. Printed per seed and frame
step: t_rel (%) and r_rel (deg/100 m) over 5-20 m segments, and the median ratio of estimated to true step length.
``--scene turn``: the turning street (``make_turning_scene``: a 90 degree right turn at 4-7 degrees a frame);
``--scene follow``: the street with a truck ahead in the lane at the rig's speed (``make_following_scene``: about a
third of the image, moving far less than the world; ``--lead-weave`` metres of sideways weave, ``--lead-speed``
its speed against the rig's). The last column is the share of the inliers on the moving object (the van, the truck);
``--render-size``: render at this size (e.g. 1241x376, KITTI's) and let the estimators resize to ``--size``.
"""
from __future__ import annotations

import argparse

import numpy as np

from egomotion.data.synthetic import make_following_scene, make_turning_scene, render_sequence
from egomotion.evaluation.odometry import evaluate_odometry
from egomotion.poses import accumulate

from .common import format_table, guided_motions, machine_description

LENGTHS = (5.0, 10.0, 15.0, 20.0)  # the renders are ~30 m long


def estimators(size: str) -> dict:
    from egomotion.estimator_options import EstimatorOptions

    from .odometry import build

    return {"ours": EstimatorOptions(size=size).build(),
            "ours, no motion prior": EstimatorOptions(size=size, motion_prior=False).build(),
            "peer": build("peer", size)}


def mover_share(motions: list, frames: list) -> float | None:
    """The share of the inliers, over all pairs, on the independently moving object (None: no dense inlier masks,
    as the peer has none)."""
    on_mover = total = 0
    for motion, frame in zip(motions, frames):
        mask = getattr(motion, "inlier_mask", None)
        if mask is None or mask.shape != frame.moving_mask.shape:
            return None
        on_mover += int(np.count_nonzero(mask & frame.moving_mask))
        total += int(np.count_nonzero(mask))
    return on_mover / total if total else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="0,1,2", help="scene seeds (comma-separated)")
    parser.add_argument("--frames", type=int, default=31, help="frames rendered per scene")
    parser.add_argument("--frame-steps", default="1,2", help="pair every K-th frame (comma-separated Ks)")
    parser.add_argument("--size", default="448x128", help="processing size WIDTHxHEIGHT")
    parser.add_argument("--scene", choices=("street", "turn", "follow"), default="street",
                        help="the straight street corridor, the turning street, or the street behind a truck")
    parser.add_argument("--lead-weave", type=float, default=0.5, help="--scene follow: the truck's weave, metres")
    parser.add_argument("--lead-speed", type=float, default=1.0,
                        help="--scene follow: the truck's speed as a multiple of the rig's")
    parser.add_argument("--render-size", default=None, help="render size WIDTHxHEIGHT (default: the processing size)")
    args = parser.parse_args(argv)
    width, height = (int(v) for v in (args.render_size or args.size).split("x"))
    # rendered at the processing size, the estimators keep it; else they resize like on KITTI
    methods = estimators("native" if args.render_size in (None, args.size) else args.size)
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        scene = None  # the street: render_sequence's own
        if args.scene == "turn":
            scene = make_turning_scene(seed)
        elif args.scene == "follow":
            scene = make_following_scene(seed, relative_speed=args.lead_speed, weave=args.lead_weave)
        rendered = render_sequence(args.frames, width, height, seed=seed, scene=scene)
        camera = rendered[0].camera
        truth = accumulate([f.pose for f in rendered[:-1]])
        for step in (int(k) for k in args.frame_steps.split(",")):
            frames, gt = rendered[::step], truth[::step]
            for name, estimator in methods.items():
                motions = guided_motions(estimator, frames, camera, range(0, step * len(frames), step))
                steps = [np.linalg.norm(m.pose[:3, 3]) / np.linalg.norm((np.linalg.inv(gt[i]) @ gt[i + 1])[:3, 3])
                         for i, m in enumerate(motions)]
                metrics = evaluate_odometry(gt, accumulate([m.pose for m in motions]), lengths=LENGTHS,
                                            step=max(1, 5 // step))
                rows.append([seed, step, name, metrics.t_rel_percent, metrics.r_rel_deg_per_100m,
                             float(np.median(steps)), mover_share(motions, frames)])
    rendered_at = f", rendered at {args.render_size}" if args.render_size else ""
    print(f"synthetic {args.scene} scenes at {args.size}{rendered_at} on {machine_description()}; segments "
          f"{', '.join(f'{v:g}' for v in LENGTHS)} m")
    print(format_table(["seed", "frame step", "method", "t_rel %", "r_rel deg/100m", "step length / true",
                        "inliers on the mover"], rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
