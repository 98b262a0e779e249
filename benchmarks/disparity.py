"""The classical front end's disparity against the exact disparity of the synthetic renders, for variations of
its settings: the error itself, apart from what the odometry makes of it.

    python -m benchmarks.disparity [--scene street|turn|follow] [--seeds 0,1] [--sizes 448x128,1241x376]
                                   [--set classical.FIELD=V1,V2 ...]

Printed per size, seed and setting (the defaults first, then every combination of the ``--set`` values, as
``benchmarks.sweep``): the median and mean absolute error (px) over the pixels both the estimate and the render
call valid, the median signed error (a bias), the share of the estimate's valid pixels, and the share of its
sub-pixel fractions under a quarter pixel (SGBM's pull towards whole pixels makes it larger than 0.25).
"""
from __future__ import annotations

import argparse

import numpy as np

from egomotion.data.synthetic import make_following_scene, make_turning_scene, render_sequence
from egomotion.frontends.classical import ClassicalFrontend
from egomotion.images import to_gray

from .common import format_table, machine_description
from .sweep import parse_setting, setting_overrides


def scene_for(name: str, seed: int):
    """The synthetic scene ``name`` of ``seed`` (None: ``render_sequence``'s own street)."""
    if name == "turn":
        return make_turning_scene(seed)
    if name == "follow":
        return make_following_scene(seed)
    return None


def disparity_errors(frontend: ClassicalFrontend, frame) -> list[float]:
    """[median |error|, mean |error|, median error, valid share, share of fractions < 0.25] of ``frontend``'s
    disparity of one rendered stereo frame against the render's own."""
    width, height = frame.camera.size
    disparity, valid = frontend.disparity(to_gray(frame.left), to_gray(frame.right), (width, height))
    both = valid & frame.disparity_valid
    error = disparity[both] - frame.disparity[both]
    fractions = np.modf(disparity[valid])[0]
    return [float(np.median(np.abs(error))), float(np.mean(np.abs(error))), float(np.median(error)),
            float(valid.mean()), float(np.mean(fractions < 0.25))]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", choices=("street", "turn", "follow"), default="follow")
    parser.add_argument("--seeds", default="0,1", help="scene seeds (comma-separated)")
    parser.add_argument("--sizes", default="448x128,1241x376", help="render sizes WIDTHxHEIGHT (comma-separated)")
    parser.add_argument("--set", action="append", default=[], metavar="classical.FIELD=V1,V2",
                        help="ClassicalConfig values to compare (repeatable; every combination runs)")
    args = parser.parse_args(argv)
    try:
        settings = [parse_setting(text) for text in args.set]
    except ValueError as exc:
        parser.error(str(exc))
    if any(group != "classical" for group, _, _ in settings):
        parser.error("--set takes classical.FIELD=V1,V2 only: the disparity is the classical front end's")
    runs = [{field: value for (_, field), value in overrides.items()} for overrides in setting_overrides(settings)]
    rows = []
    for size in args.sizes.split(","):
        width, height = (int(v) for v in size.lower().split("x"))
        for seed in (int(s) for s in args.seeds.split(",")):
            frame = render_sequence(1, width, height, seed=seed, scene=scene_for(args.scene, seed))[0]
            for fields in runs:
                label = ", ".join(f"{k}={v}" for k, v in fields.items()) or "defaults"
                rows.append([size, seed, label, *disparity_errors(ClassicalFrontend(**fields), frame)])
    print(f"disparity of the synthetic {args.scene} scene's first frame against its exact disparity, on "
          f"{machine_description()}")
    print(format_table(["size", "seed", "setting", "median |err| px", "mean |err| px", "median err px",
                        "valid", "fractions < 0.25"], rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
