"""The classical front end's disparity against an exact or measured one, for variations of its settings: the
error itself, apart from what the odometry makes of it.

    python -m benchmarks.disparity [--scene street|turn|follow|kitti2015|motorcycle] [--seeds 0,1]
                                   [--sizes 448x128,1241x376] [--set classical.FIELD=V1,V2 ...]

The scenes: the synthetic renders' first frame (exact disparity; one per seed), or real images of the shared data
(``--seeds`` ignored): ``kitti2015``, KITTI 2015 training pair 000046 against its LiDAR disparity (``disp_occ_0``,
sparse), and ``motorcycle``, Middlebury 2014 Motorcycle at quarter size against its dense ground truth. A real
pair is brought to each size by area averaging and its ground truth by its nearest pixel, scaled with the width.

Printed per size, seed and setting (the defaults first, then every combination of the ``--set`` values, as
``benchmarks.sweep``): the median and mean absolute error (px) over the pixels both the estimate and the ground
truth call valid, the median signed error (a bias), the share of the estimate's valid pixels, and the share of its
sub-pixel fractions under a quarter pixel (SGBM's pull towards whole pixels makes it larger than 0.25).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from egomotion.data.synthetic import make_following_scene, make_turning_scene, render_sequence
from egomotion.frontends.classical import ClassicalFrontend
from egomotion.images import read_image, to_gray

from .common import SHARED_DATA, format_table, machine_description
from .sweep import parse_setting, setting_overrides

REAL_SCENES = ("kitti2015", "motorcycle")


@dataclass(frozen=True)
class StereoTruth:
    """A stereo pair (grey uint8) with its ground-truth disparity (px at its size) and where that is known."""

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    disparity_valid: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.left.shape[1], self.left.shape[0]


def real_pair(name: str, data: Path = SHARED_DATA) -> StereoTruth:
    """The real pair ``name`` (:data:`REAL_SCENES`) of the shared data at its own size; ``FileNotFoundError`` naming
    the file that is missing."""
    from egomotion.data.kitti_png import read_disparity_png

    if name == "kitti2015":
        folder = data / "kitti2015_stereo_000046" / "training"
        disparity, valid = read_disparity_png(folder / "disp_occ_0" / "000046_10.png")
        images = (folder / "image_2" / "000046_10.png", folder / "image_3" / "000046_10.png")
    else:
        folder = data / "middlebury2014_motorcycle_quarter"
        disparity = np.load(folder / "motorcycle_disp.npz")["arr_0"]
        valid = np.isfinite(disparity)
        images = (folder / "motorcycle_left.png", folder / "motorcycle_right.png")
    left, right = (to_gray(read_image(path)) for path in images)
    return StereoTruth(left, right, np.where(valid, disparity, 0.0).astype(np.float32), valid)


def resized_pair(pair: StereoTruth, size: tuple[int, int]) -> StereoTruth:
    """``pair`` at ``size`` (width, height): images by area averaging, the ground truth by its nearest pixel (a
    sparse map is not blended across its holes) in that size's pixels."""
    if size == pair.size:
        return pair
    area = [cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in (pair.left, pair.right)]
    nearest = [cv2.resize(m, size, interpolation=cv2.INTER_NEAREST)
               for m in (pair.disparity, pair.disparity_valid.astype(np.uint8))]
    return StereoTruth(area[0], area[1], nearest[0] * np.float32(size[0] / pair.size[0]), nearest[1] > 0)


def scene_for(name: str, seed: int):
    """The synthetic scene ``name`` of ``seed`` (None: ``render_sequence``'s own street)."""
    if name == "turn":
        return make_turning_scene(seed)
    if name == "follow":
        return make_following_scene(seed)
    return None


def disparity_errors(frontend: ClassicalFrontend, pair: StereoTruth) -> list[float]:
    """[median |error|, mean |error|, median error, valid share, share of fractions < 0.25] of ``frontend``'s
    disparity of one stereo pair against its ground truth."""
    disparity, valid = frontend.disparity(pair.left, pair.right, pair.size)
    both = valid & pair.disparity_valid
    error = disparity[both] - pair.disparity[both]
    fractions = np.modf(disparity[valid])[0]
    return [float(np.median(np.abs(error))), float(np.mean(np.abs(error))), float(np.median(error)),
            float(valid.mean()), float(np.mean(fractions < 0.25))]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", choices=("street", "turn", "follow", *REAL_SCENES), default="follow")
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
    try:
        real = real_pair(args.scene) if args.scene in REAL_SCENES else None
    except FileNotFoundError as error:
        parser.error(f"--scene {args.scene}: {error} (set EGOMOTION_SHARED_DATA)")
    for size in args.sizes.split(","):
        width, height = (int(v) for v in size.lower().split("x"))
        for seed in ([0] if real else (int(s) for s in args.seeds.split(","))):
            if real:
                pair = resized_pair(real, (width, height))
            else:
                frame = render_sequence(1, width, height, seed=seed, scene=scene_for(args.scene, seed))[0]
                pair = StereoTruth(to_gray(frame.left), to_gray(frame.right), frame.disparity, frame.disparity_valid)
            for fields in runs:
                label = ", ".join(f"{k}={v}" for k, v in fields.items()) or "defaults"
                rows.append([size, seed, label, *disparity_errors(ClassicalFrontend(**fields), pair)])
    what = (f"the real {args.scene} pair against its ground truth" if real else
            f"the synthetic {args.scene} scene's first frame against its exact disparity")
    print(f"disparity of {what}, on {machine_description()}")
    print(format_table(["size", "seed", "setting", "median |err| px", "mean |err| px", "median err px",
                        "valid", "fractions < 0.25"], rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
