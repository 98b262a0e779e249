"""Speed as a user meets it: whole processes of ours and the peers, timed in alternation, with their accuracy.

    python -m benchmarks.speed [--repeats 3] [--sizes 448x128,native] [--clips 00,02,06] [--data DIR]
                               [--skip-startup] [--no-orbslam3] [--json OUT]

Each row runs ``egomotion run --quiet`` (ours, default settings) and the OpenCV KLT + PnP peer
(``python -m egomotion.cli.peer``, the same outputs) as separate processes, A B A B ... ``--repeats``
times, and reports the median wall time of each, the **median of the pairwise ratios** peer / ours (the machine is
shared and noisy; a pair runs back to back, so both see about the same load), CPU seconds (user + system, all
threads and children), the per-frame rate each process prints for its frames alone (start-up excluded), and t_rel /
r_rel of each from its own ``poses.txt`` (10-50 m segments), pooled over the clips the devkit's way. ORB-SLAM3
(``egomotion.baselines.orbslam3``, the ``baselines`` extra) joins the rows where it is installed.

Start-up: a 2-frame run of the bundled sample at 448x128 (ours and the peer, alternated), and ``egomotion worker``
from its start to its "worker serving" log line against a router started once beforehand.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .common import REPO, SHARED_DATA, StereoClip, cpu_seconds, discover_stereo_clips, format_table, segment_step

LENGTHS = [10.0, 20.0, 30.0, 40.0, 50.0]  # the extracts are 28-84 m long (benchmarks.odometry's segments)
SUMMARY = re.compile(r"frame pairs in [\d.]+ s \(([\d.]+) frames/s\)")  # egomotion run and the OpenCV peer
TRACK = re.compile(r"([\d.]+) ms a track call")  # ORB-SLAM3's summary line
SAMPLE = REPO / "egomotion" / "sample" / "kitti"


@dataclass
class Method:
    """A command that runs one estimator over a sequence as a whole process, writing ``poses.txt`` to ``--out``."""

    name: str
    command: list[str]

    def argv(self, root: Path, sequence: str, size: str, out: Path, max_frames: int | None = None) -> list[str]:
        argv = [*self.command, "--data", str(root), "--sequence", sequence, "--size", size, "--out", str(out)]
        return argv + ([] if max_frames is None else ["--max-frames", str(max_frames)])


OURS = Method("ours", [sys.executable, "-m", "egomotion", "run", "--quiet"])
PEER = Method("opencv-peer", [sys.executable, "-m", "egomotion.cli.peer", "--quiet"])
ORBSLAM3 = Method("orbslam3", [sys.executable, "-m", "egomotion.baselines.orbslam3", "--no-pace"])  # as fast as it tracks


@dataclass
class Run:
    """One timed process."""

    wall_s: float
    cpu_s: float
    frames_per_s: float | None  # the process's own rate over its frame pairs (start-up excluded)
    poses: np.ndarray | None


@dataclass
class Row:
    clip: str
    size: str
    runs: dict[str, list[Run]] = field(default_factory=dict)


def timed_process(argv: list[str], out: Path) -> Run:
    """Run ``argv`` to the end; its wall and CPU time, its printed rate and the poses it wrote."""
    cpu_before, start = cpu_seconds(children_only=True), time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, timeout=1800)
    wall, cpu = time.perf_counter() - start, cpu_seconds(children_only=True) - cpu_before
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({done.returncode}): {done.stderr.strip()[-800:]}")
    match, track = SUMMARY.search(done.stderr), TRACK.search(done.stderr)
    rate = float(match.group(1)) if match else 1e3 / float(track.group(1)) if track and float(track.group(1)) else None
    poses_file = out / "poses.txt"
    poses = None
    if poses_file.is_file():
        from egomotion.poses import read_kitti_poses

        poses = read_kitti_poses(poses_file)
    return Run(wall, cpu, rate, poses)


def alternate(methods: list[Method], root: Path, sequence: str, size: str, repeats: int,
              max_frames: int | None = None) -> dict[str, list[Run]]:
    """``repeats`` rounds of every method in turn (A B A B ...), each in a fresh output folder."""
    runs: dict[str, list[Run]] = {m.name: [] for m in methods}
    for _ in range(repeats):
        for method in methods:
            with tempfile.TemporaryDirectory(prefix=f"bench-speed-{method.name}-") as out:
                runs[method.name].append(timed_process(method.argv(root, sequence, size, Path(out), max_frames),
                                                       Path(out)))
    return runs


def pairwise_ratio(ours: list[Run], theirs: list[Run]) -> float:
    """Median over rounds of their wall time over ours (> 1: ours is faster)."""
    return statistics.median(t.wall_s / o.wall_s for o, t in zip(ours, theirs))


def _odometry(clip: StereoClip, poses: np.ndarray | None):
    from egomotion.data.kitti import open_kitti_sequence
    from egomotion.evaluation.odometry import evaluate_odometry

    if poses is None:
        return None
    gt = open_kitti_sequence(clip.root, clip.sequence).gt_poses
    gt = np.linalg.inv(gt[0]) @ gt
    return evaluate_odometry(gt[:len(poses)], poses, lengths=LENGTHS, step=segment_step(1))


def worker_ready_s(repeats: int) -> list[float]:
    """Seconds from starting ``egomotion worker`` to its "worker serving" log line, with a router already up."""
    import socket

    with socket.socket() as probe:  # a free loopback port for this router
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "egomotion", "router", "--listen", endpoint], cwd=REPO,
                              stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(router, "listening", 30.0)
        seconds = []
        for _ in range(repeats):
            start = time.perf_counter()
            worker = subprocess.Popen([sys.executable, "-m", "egomotion", "worker", "--connect", endpoint],
                                      cwd=REPO, stderr=subprocess.PIPE, text=True,
                                      env={**os.environ, "EGOMOTION_LOG_LEVEL": "INFO"})  # the ready line is INFO
            try:
                _wait_for(worker, "worker serving", 60.0)
                seconds.append(time.perf_counter() - start)
            finally:
                worker.terminate()
                worker.wait(timeout=30)
        return seconds
    finally:
        router.terminate()
        router.wait(timeout=30)


def _wait_for(process: subprocess.Popen, text: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        if not line and process.poll() is not None:
            break
        seen.append(line)
        if text in line:
            return
    raise RuntimeError(f"{' '.join(process.args)} did not print {text!r}: {''.join(seen)[-800:]}")


def _median(values) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def report(rows: list[Row], clips: dict[str, StereoClip]) -> str:
    from egomotion.evaluation.odometry import pool_sequences

    methods = list(dict.fromkeys(name for row in rows for name in row.runs))
    table, pooled = [], {}
    for row in rows:
        ours = row.runs.get("ours", [])
        for name, runs in row.runs.items():
            # accuracy of the median-time run (deterministic methods give the same poses every round)
            run = sorted(runs, key=lambda r: r.wall_s)[len(runs) // 2]
            odometry = _odometry(clips[row.clip], run.poses)
            if odometry is not None:
                pooled.setdefault((row.size, name), {})[row.clip] = odometry
            ratio = pairwise_ratio(ours, runs) if name != "ours" and ours else None
            table.append([row.clip, row.size, name, _median(r.wall_s for r in runs), _median(r.cpu_s for r in runs),
                          _median(r.frames_per_s for r in runs), ratio,
                          odometry and odometry.t_rel_percent, odometry and odometry.r_rel_deg_per_100m])
    text = format_table(["clip", "size", "method", "wall s", "CPU s", "frames/s (own)", "its wall / ours",
                         "t_rel %", "r_rel deg/100m"], table)
    pooled_rows = []
    for (size, name), per_clip in sorted(pooled.items()):
        p = pool_sequences(per_clip)
        pooled_rows.append([size, name, len(per_clip), p.t_rel_percent, p.r_rel_deg_per_100m])
    return text + "\n\n" + format_table(["size", "method", "clips pooled", "t_rel %", "r_rel deg/100m"],
                                        pooled_rows) + f"\n(methods: {', '.join(methods)})"


def orbslam3_available() -> bool:
    import importlib.util

    return (importlib.util.find_spec("pyorbslam3") is not None
            and importlib.util.find_spec("egomotion.baselines.orbslam3") is not None)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(SHARED_DATA), help="folder holding the KITTI-layout extracts")
    parser.add_argument("--repeats", type=int, default=3, help="rounds of A B alternation per row (default 3)")
    parser.add_argument("--sizes", default="448x128,native")
    parser.add_argument("--clips", default=None, help="sequence names to keep, e.g. 00,06 (default: all)")
    parser.add_argument("--skip-startup", action="store_true", help="no start-up rows")
    parser.add_argument("--no-orbslam3", action="store_true", help="leave ORB-SLAM3 out even where installed")
    parser.add_argument("--json", default=None, help="also write the raw timings here")
    args = parser.parse_args(argv)

    print(f"{os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.2f} at the start (shared machine: "
          "compare the pairwise ratios)", flush=True)
    methods = [OURS, PEER] + ([ORBSLAM3] if orbslam3_available() and not args.no_orbslam3 else [])
    raw: dict = {}
    if not args.skip_startup:
        startup = alternate([OURS, PEER], SAMPLE, "06", "448x128", max(args.repeats, 5), max_frames=2)
        ready = worker_ready_s(max(args.repeats, 3))
        print("\nstart-up (2-frame run of the bundled sample, 448x128; worker to 'worker serving')")
        print(format_table(["what", "median wall s", "min wall s", "median CPU s"], [
            ["egomotion run, 2 frames", _median(r.wall_s for r in startup["ours"]),
             min(r.wall_s for r in startup["ours"]), _median(r.cpu_s for r in startup["ours"])],
            ["peer, 2 frames", _median(r.wall_s for r in startup["opencv-peer"]),
             min(r.wall_s for r in startup["opencv-peer"]), _median(r.cpu_s for r in startup["opencv-peer"])],
            ["egomotion worker to ready", _median(ready), min(ready), None]]), flush=True)
        raw["startup"] = {"run": [r.wall_s for r in startup["ours"]], "peer": [r.wall_s for r in startup["opencv-peer"]],
                          "worker_ready": ready}

    keep = None if args.clips is None else set(args.clips.split(","))
    clips = {c.name: c for c in discover_stereo_clips(args.data) if keep is None or c.sequence in keep}
    rows = []
    for size in args.sizes.split(","):
        for clip in clips.values():
            row = Row(clip.name, size, alternate(methods, clip.root, clip.sequence, size, args.repeats))
            rows.append(row)
            print(f"  done {clip.name} {size}", file=sys.stderr, flush=True)
    print()
    print(report(rows, clips))
    if args.json:
        raw["rows"] = [{"clip": r.clip, "size": r.size,
                        "runs": {k: [{"wall_s": x.wall_s, "cpu_s": x.cpu_s, "frames_per_s": x.frames_per_s}
                                     for x in v] for k, v in r.runs.items()}} for r in rows]
        Path(args.json).write_text(json.dumps(raw, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
