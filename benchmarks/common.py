"""Helpers shared by the benchmarks: where the data is, finding stereo extracts, summarising runs."""
from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("EGOMOTION_SHARED_DATA", REPO.parent / "shared" / "data"))

STEREO_FOLDERS = (("image_0", "image_1"), ("image_2", "image_3"))


@dataclass(frozen=True)
class StereoClip:
    """A KITTI-layout stereo extract with ground truth: ``root/sequences/<sequence>``, ``root/poses/<sequence>.txt``."""

    name: str  # the folder name under the data root, e.g. kitti_odom_06_stereo_f000-050
    root: Path
    sequence: str
    frame_step: int = 1  # its consecutive frames are this many frames of the drive apart (a wide-protocol condition)


def discover_stereo_clips(data_root: str | Path = SHARED_DATA) -> list[StereoClip]:
    """Every KITTI-layout sequence under ``data_root/*/`` that has a left and a right image folder
    and a ground-truth pose file (found by layout, not by name)."""
    data_root = Path(data_root)
    if not data_root.is_dir():
        raise FileNotFoundError(f"data folder not found: {data_root} (set EGOMOTION_SHARED_DATA)")
    clips = []
    for root in sorted(p for p in data_root.iterdir() if p.is_dir()):
        sequences = root / "sequences"
        if not sequences.is_dir():
            continue
        for seq_dir in sorted(p for p in sequences.iterdir() if p.is_dir()):
            stereo = any((seq_dir / a).is_dir() and (seq_dir / b).is_dir() for a, b in STEREO_FOLDERS)
            if stereo and (seq_dir / "calib.txt").is_file() and (root / "poses" / f"{seq_dir.name}.txt").is_file():
                clips.append(StereoClip(root.name, root, seq_dir.name))
    return clips


def guided_motions(estimator, frames: Sequence, camera, indices: Sequence[int]) -> list:
    """``estimator.step`` on each consecutive pair of ``frames`` (``indices``: each frame's index), each pair guided
    as ``egomotion run`` guides it (:class:`egomotion.odometry.SequenceOdometry`); estimators without guides (the
    OpenCV peer) step every pair on its own. With the windowed refinement on, the motions' poses are its final
    ones, as in ``egomotion run``; with the symmetric disparity each pair's geometry gets its t+1 frame prepared.
    """
    from egomotion.odometry import SequenceOdometry

    odometry = SequenceOdometry(estimator)
    motions: list = []
    final = odometry.final_motions(motions.append)
    # an estimator that fits each pair's t+1 disparity: each frame prepared once, for the pair it ends and the one
    # it starts, as egomotion run does
    with_following = bool(getattr(estimator, "uses_following_disparity", False))
    ready = None
    for (a, b), start, end in zip(zip(frames, frames[1:]), indices, indices[1:]):
        if not odometry.uses_guides and final is None and not with_following:
            motions.append(estimator.step(a.left, a.right, b.left, camera))
            continue
        following = estimator.prepare(b.left, b.right, camera) if with_following else None
        measurement = estimator.measure(a.left, a.right, b.left, camera, prepared=ready,
                                        guide=odometry.guide(start, end))
        motion = estimator.solve(measurement, following)
        ready = following
        odometry.record(start, end, motion)
        if final is None:
            motions.append(motion)
        else:
            final.add(motion, measurement.output.flow, measurement.output.disparity, measurement.camera)
    if final is not None:
        final.flush()
    return motions


def segment_step(frame_step: int) -> int:
    """Devkit segment starts, in pairs, for pairs ``frame_step`` frames apart: every 10 frames of the drive."""
    from egomotion.evaluation.odometry import DEFAULT_STEP

    return max(1, DEFAULT_STEP // frame_step)


def stage_means(timings: Iterable[dict[str, float]]) -> dict[str, float]:
    """Mean time per stage (ms) over frames; a stage missing in a frame counts as absent, not as 0."""
    sums: dict[str, list[float]] = {}
    for t in timings:
        for key, value in t.items():
            sums.setdefault(key, []).append(value)
    return {key: float(np.mean(values)) for key, values in sums.items()}


def cpu_seconds(children_only: bool = False) -> float:
    """CPU seconds (user + system, all threads) this process and its ended child processes have used, or the
    children alone: what a benchmark's work cost on the cores, waiting for one excluded."""
    import resource

    who = (resource.RUSAGE_CHILDREN,) if children_only else (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
    return sum(usage.ru_utime + usage.ru_stime for usage in map(resource.getrusage, who))


def machine_description() -> str:
    """A one-line description of where the figures were measured, with the thread settings in force now
    (building an Estimator sets them: call this after building one)."""
    import cv2
    import torch

    cores = os.cpu_count() or 0
    return (f"{platform.processor() or platform.machine()}, {cores} CPU cores, torch threads {torch.get_num_threads()}, "
            f"OpenCV threads {cv2.getNumThreads()}, {platform.system()}")


def write_json(path: str | Path, report: dict) -> None:
    """Write a benchmark's figures as indented JSON (the folder made if needed) and say where."""
    import json

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {path}")


def format_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A plain-text table with right-aligned columns (first column left-aligned)."""
    cells = [[str(h) for h in header]] + [[_cell(v) for v in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = []
    for n, row in enumerate(cells):
        lines.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))))
        if n == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """The same table as :func:`format_table`, as Markdown (for docs/)."""
    lines = ["| " + " | ".join(str(h) for h in header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _cell(value: object) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}" if abs(value) < 100 else f"{value:.1f}"
    return str(value)
