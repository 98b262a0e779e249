"""The poses of every shared stereo clip under a grid of run settings, saved to compare two versions of the code.

    python -m benchmarks.pose_digest --out DIR [--data DIR] [--quick]
    python -m benchmarks.pose_digest --compare DIR_BEFORE DIR_AFTER

A refactor that must not move the results (the sequence layer, a front end split into modules) is checked by
running the first command before and after it and the second on the two folders: every pose must be equal to the
last bit. The grid: each clip at 448x128 and native, pairs 1 and 4 frames apart (the motion prior's restarts and
fallback), one process and two (split runs), and on 06 the windowed refinement of 3 pairs.
"""
from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

from .common import SHARED_DATA, discover_stereo_clips


def settings(quick: bool) -> list[tuple[str, int, int, int]]:
    """(size, frame step, processes, window) of each run; ``quick``: 448x128, consecutive pairs only."""
    sizes, steps = (("448x128",), (1,)) if quick else (("448x128", "native"), (1, 4))
    return [(size, step, processes, window) for size, step, processes, window
            in itertools.product(sizes, steps, (1, 2), (0, 3)) if window == 0 or step == 1]


def record(out: Path, data: Path, quick: bool) -> int:
    """Run the grid and write ``CLIP_SIZE_sSTEP_pPROCESSES_wWINDOW.npy`` (the (N-1, 4, 4) relative poses)."""
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.estimator_options import EstimatorOptions
    from egomotion.odometry import estimate_sequence

    out.mkdir(parents=True, exist_ok=True)
    for clip in discover_stereo_clips(data):
        for size, step, processes, window in settings(quick):
            if window and not clip.sequence == "06":
                continue
            sequence = open_kitti_sequence(clip.root, clip.sequence)
            sequence = sequence.window(0, len(sequence), step) if step > 1 else sequence
            estimator = EstimatorOptions(frontend="classical", size=size, window=window).build()
            started = time.perf_counter()
            motions = estimate_sequence(sequence, estimator, processes=processes)
            name = f"{clip.sequence}_{size}_s{step}_p{processes}_w{window}"
            np.save(out / f"{name}.npy", np.stack([m.pose for m in motions]))
            print(f"{name}: {len(motions)} pairs in {time.perf_counter() - started:.1f} s", flush=True)
    return 0


def compare(before: Path, after: Path) -> int:
    """0 when every run of ``before`` has the identical poses in ``after``; 1 (naming the runs) otherwise."""
    names = sorted(p.name for p in before.glob("*.npy"))
    different = [n for n in names if not (after / n).is_file() or not np.array_equal(np.load(before / n),
                                                                                      np.load(after / n))]
    for name in different:
        print(f"different or missing: {name}")
    print(f"{len(names) - len(different)} of {len(names)} runs identical")
    return 1 if different or not names else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.pose_digest", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, help="folder to write the poses of each run to")
    parser.add_argument("--data", type=Path, default=SHARED_DATA, help="the shared data folder (default: %(default)s)")
    parser.add_argument("--quick", action="store_true", help="448x128 and consecutive pairs only")
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"), help="compare two folders")
    args = parser.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    if args.out is None:
        parser.error("give --out DIR (or --compare BEFORE AFTER)")
    return record(args.out, args.data, args.quick)


if __name__ == "__main__":
    sys.exit(main())
