"""The CPU a frame of ours cannot go below: the stages every pair runs before any geometry, one thread each.

    python -m benchmarks.floor [--sizes 448x128,native] [--clip 00] [--pairs 20] [--peer-fps 55.6]

For each size, over the first ``--pairs`` pairs of a shared clip: decoding both PNGs of a frame
(``egomotion.images.read_image``), bringing them to the processing size (``egomotion.images.resize``), SGBM
(``ClassicalFrontend.disparity``) and DIS with its forward-backward check (``ClassicalFrontend.flow``, unguided),
each timed with ``time.thread_time`` on one thread (the front end's own threads off), medians in ms. Their sum is
a floor: RANSAC, the exact refinement and the motion prior come on top. Spread perfectly over this machine's cores
it bounds the frame rate; ``--peer-fps`` (the OpenCV peer's own rate from ``benchmarks.speed``) adds the budget a
frame 1.8x the peer's rate leaves (the 448x128 speed target).
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Callable

from .common import SHARED_DATA, discover_stereo_clips, format_table, machine_description


def thread_ms(work: Callable[[], object]) -> float:
    """CPU ms of this thread that ``work`` takes."""
    started = time.thread_time()
    work()
    return (time.thread_time() - started) * 1e3


def stage_floor(size: str, clip, pairs: int) -> dict[str, float]:
    """Median CPU ms a pair of each floor stage at ``size`` ("WxH" or "native") on ``clip``'s first pairs."""
    import cv2

    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.frontends.classical import ClassicalFrontend
    from egomotion.images import read_image, resize, to_gray

    cv2.setNumThreads(1)
    sequence = open_kitti_sequence(clip.root, clip.sequence)
    width, height = sequence.camera.size if size == "native" else (int(v) for v in size.split("x"))
    frontend = ClassicalFrontend(concurrent=False)
    times: dict[str, list[float]] = {"decode": [], "resize": [], "disparity": [], "flow": []}
    for index in range(min(pairs, len(sequence) - 1)):
        paths = (sequence.left_paths[index], sequence.right_paths[index], sequence.left_paths[index + 1])
        images: list = []
        times["decode"].append(sum(thread_ms(lambda p=p: images.append(read_image(p))) for p in paths[:2]))
        images.append(read_image(paths[2]))  # the next frame's left: decoded with its own frame, not counted twice
        grey: list = []
        times["resize"].append(sum(thread_ms(lambda im=im: grey.append(resize(to_gray(im), width, height)))
                                   for im in images[:2]))
        following = resize(to_gray(images[2]), width, height)
        maps = frontend.map_size(width, height)
        times["disparity"].append(thread_ms(lambda: frontend.disparity(grey[0], grey[1], maps)))
        times["flow"].append(thread_ms(lambda: frontend.flow(grey[0], following, None, maps)))
    return {stage: statistics.median(values) for stage, values in times.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(SHARED_DATA), help="folder holding the KITTI-layout extracts")
    parser.add_argument("--sizes", default="448x128,native")
    parser.add_argument("--clip", default="00", help="sequence name of the shared clip to time (default 00)")
    parser.add_argument("--pairs", type=int, default=20, help="pairs timed per size (default 20)")
    parser.add_argument("--peer-fps", type=float, default=None,
                        help="the OpenCV peer's frames/s (benchmarks.speed): adds the CPU budget of 1.8x that rate")
    args = parser.parse_args(argv)
    clips = [c for c in discover_stereo_clips(args.data) if c.sequence == args.clip]
    if not clips:
        parser.error(f"no stereo clip {args.clip!r} under {args.data}")
    cores = len(os.sched_getaffinity(0))
    rows = []
    for size in (s for s in args.sizes.split(",") if s):
        stages = stage_floor(size, clips[0], args.pairs)
        total = sum(stages.values())
        row = [size, *(stages[k] for k in ("decode", "resize", "disparity", "flow")), total, cores * 1e3 / total]
        if args.peer_fps:
            row.append(cores * 1e3 / (1.8 * args.peer_fps))
        rows.append(row)
    header = ["size", "decode ms", "resize ms", "SGBM ms", "DIS + check ms", "floor ms",
              f"bound frames/s ({cores} cores)"]
    if args.peer_fps:
        header.append(f"CPU ms a frame at 1.8x {args.peer_fps:g} frames/s")
    print(f"CPU a pair, one thread a stage, median of {args.pairs} pairs of {args.clip}, on {machine_description()}")
    print(format_table(header, rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
