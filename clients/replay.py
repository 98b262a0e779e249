"""Replay a KITTI sequence as a vehicle through the streaming SDK (``egomotion stream``, ``benchmarks.stream``).

Writes ``poses.txt`` (KITTI rows, as ``egomotion run``) and ``stream.csv`` (per frame: status, end-to-end latency).
"""
from __future__ import annotations

import csv
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from egomotion.data.kitti import KittiSequence
from egomotion.poses import write_kitti_poses
from egomotion.settings.streaming import StreamSettings

from .stream import ResultTimeout, StreamResult, Trajectory, VehicleClient

STREAM_CSV_FIELDS = ["seq", "frame", "status", "latency_ms", "prev_seq", "reset", "inlier_ratio", "worker_id",
                     "error_code", "reason"]


@dataclass
class ReplaySummary:
    """What a replay produced."""

    frames: int
    results: dict[int, StreamResult]
    duplicates: int
    wall_s: float
    poses: np.ndarray
    files: list[str] = field(default_factory=list)

    @property
    def answered(self) -> int:
        return len(self.results)

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.results.values())

    @property
    def dropped(self) -> int:
        """Frames the workers' overload policy answered without estimating them."""
        return sum(r.dropped for r in self.results.values())

    def latencies_ms(self) -> np.ndarray:
        return np.array([r.latency_s * 1e3 for r in self.results.values() if r.latency_s is not None])

    def describe(self) -> str:
        lat = self.latencies_ms()
        text = (f"{self.frames} frames in {self.wall_s:.1f} s ({self.frames / max(self.wall_s, 1e-9):.1f} frames/s): "
                f"{self.count('ok')} ok, {self.count('no_estimate')} no_estimate, {self.count('skipped')} skipped, "
                f"{self.dropped} dropped (stale, overloaded, refused), {self.count('error')} error, "
                f"{self.frames - self.answered} unanswered")
        if lat.size:
            text += f"; end-to-end latency p50 {np.percentile(lat, 50):.1f} ms, p99 {np.percentile(lat, 99):.1f} ms"
        return text


def write_stream_csv(path: Path, frame_indices: list[int], results: dict[int, StreamResult]) -> None:
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(STREAM_CSV_FIELDS)
        for seq, frame in enumerate(frame_indices):
            r = results.get(seq)
            if r is None:
                writer.writerow([seq, frame, "timeout", "", "", "", "", "", "", "no result within the timeout"])
                continue
            h = r.header
            writer.writerow([
                seq, frame, h.status, "" if r.latency_s is None else f"{r.latency_s * 1e3:.3f}",
                "" if h.prev_seq is None else h.prev_seq, int(h.reset),
                "" if h.inlier_ratio is None else f"{h.inlier_ratio:.5f}", h.worker_id, h.error_code or "",
                h.reason or "",
            ])


def replay_sequence(sequence: KittiSequence, settings: StreamSettings, out_dir: Path | None,
                    rate_hz: float | None = None, quiet: bool = True, session=None,
                    on_result: Callable[[StreamResult], None] | None = None) -> ReplaySummary:
    """Publish every frame of ``sequence`` as vehicle ``settings.vehicle_id`` and collect the answers.

    ``rate_hz=None``: lockstep (the next frame is sent when the previous one is answered or timed out).
    Otherwise frames are published at ``rate_hz`` and results collected as they come. ``on_result`` sees each
    frame's first answer as it is collected (``egomotion stream --foxglove`` shows it live).
    """
    from tqdm import tqdm

    results: dict[int, StreamResult] = {}
    duplicates = 0
    n = len(sequence)
    bar = tqdm(total=n, unit="frame", desc=f"stream {sequence.sequence}", file=sys.stderr, disable=quiet)

    def keep(result: StreamResult) -> None:
        nonlocal duplicates
        if result.seq is None or result.seq >= n:
            return
        if result.seq in results:
            duplicates += 1
            return
        results[result.seq] = result
        bar.update(1)
        if on_result is not None:
            on_result(result)

    with VehicleClient(settings.vehicle_id, sequence.camera, settings, session=session) as client:
        client.wait_for_worker()
        started = time.perf_counter()
        if rate_hz is None:
            for i in range(n):
                frame = sequence.frame(i)
                try:
                    keep(client.request(frame.left, frame.right, capture_time=frame.timestamp))
                except ResultTimeout:
                    pass
        else:
            period = 1.0 / rate_hz
            for i in range(n):
                delay = started + i * period - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                frame = sequence.frame(i)
                client.send(frame.left, frame.right, capture_time=frame.timestamp)
                for result in client.results.drain():
                    keep(result)
            deadline = time.monotonic() + settings.result_timeout_s
            while len(results) < n and time.monotonic() < deadline:
                try:
                    keep(client.results.get(timeout=max(0.01, deadline - time.monotonic())))
                except ResultTimeout:
                    break
        wall = time.perf_counter() - started
        for result in client.results.drain():  # late duplicates are counted, not used
            keep(result)
    bar.close()

    trajectory = Trajectory()
    for result in results.values():
        trajectory.add(result)
    poses = trajectory.poses(n)
    summary = ReplaySummary(n, results, duplicates, wall, poses)
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        write_kitti_poses(out_dir / "poses.txt", poses)
        write_stream_csv(out_dir / "stream.csv", list(sequence.frame_indices), results)
        summary.files = [str(out_dir / "poses.txt"), str(out_dir / "stream.csv")]
    return summary
