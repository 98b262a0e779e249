"""What the pages show, computed from the same records and result files as ``/v1``: metric rows, the server's
sequences and other inputs (and why one cannot run), a job's metrics, and a job's frames and motions so far."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from egomotion.data.kitti import CAMERA_PAIRS
from egomotion.protocol.jobs import TERMINAL_STATES

from ..motion_log import positions, top_view
from ..runner import job_paths, open_job_sequence
from ..store import JobRecord

MAX_LISTED_SEQUENCES = 200


@dataclass(frozen=True)
class MetricSpec:
    """One row of the metrics table: ``hook`` is the ``data-metric`` name, ``key`` the ``metrics.json`` key."""

    hook: str
    key: str
    label: str
    unit: str
    decimals: int


METRICS: tuple[MetricSpec, ...] = (
    MetricSpec("t_rel", "t_rel_percent", "t_rel (KITTI devkit)", "%", 3),
    MetricSpec("r_rel", "r_rel_deg_per_100m", "r_rel (KITTI devkit)", "deg/100 m", 3),
    MetricSpec("ate", "ate_rmse_m", "ATE RMSE", "m", 3),
    MetricSpec("rpe", "rpe_trans_rmse_m", "RPE translation RMSE (per frame)", "m", 4),
    MetricSpec("rpe_rot", "rpe_rot_rmse_deg", "RPE rotation RMSE (per frame)", "deg", 4),
    MetricSpec("path_length_ratio", "path_length_ratio", "path length / ground truth", "", 4),
    MetricSpec("drift", "end_point_drift_percent", "end-point drift", "%", 3),
    MetricSpec("frames_per_second", "frames_per_second", "frames/s", "", 1),
)


def format_metric(value: Any, decimals: int) -> str:
    """The printed value (the page's JavaScript prints with the same rule: ``toFixed(decimals)``)."""
    if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
        return "n/a"
    return f"{value:.{decimals}f}"


def metric_rows(metrics: dict | None) -> list[dict[str, Any]]:
    """Rows of the metrics table; values ``None`` (shown "n/a" or "—") where unknown."""
    rows = []
    for spec in METRICS:
        value = None if metrics is None else metrics.get(spec.key)
        rows.append({"spec": spec, "value": value,
                     "text": "—" if metrics is None else format_metric(value, spec.decimals),
                     "raw": json.dumps(value)})
    return rows


def read_metrics(settings, job: JobRecord) -> dict | None:
    """``metrics.json`` of a succeeded job, or None (no ground truth, not finished, unreadable)."""
    if job.state != "succeeded" or not (job.results or {}).get("has_metrics"):
        return None
    try:
        return json.loads(job_paths(settings, job.id).metrics_file.read_text())
    except (OSError, ValueError):
        return None


def _shown_limit(job: JobRecord) -> int | None:
    return None if job.state in TERMINAL_STATES else job.frames_done


def shown_frames(settings, job: JobRecord) -> list[int]:
    """The frames the viewer offers: those saved, while the job is unfinished no more than its ``frames_done``."""
    frames = job_paths(settings, job.id).frames.frames()
    limit = _shown_limit(job)
    return frames if limit is None else frames[:limit]


def ground_truth_positions(settings, job: JobRecord) -> list[list[float]] | None:
    """Top-view ``[x, z]`` of the job's ground truth, rebased as ``/v1/jobs/{id}/ground-truth`` gives it; None
    without ground truth or once the input is gone."""
    from egomotion.pipeline import rebased_ground_truth

    try:
        gt = rebased_ground_truth(open_job_sequence(settings, job.id, job.data_path, job.sequence,
                                                    job.options.get("max_frames")))
    except (ValueError, OSError):
        return None
    return None if gt is None else top_view(gt)


def job_so_far(settings, job: JobRecord, since: int = 0, motions: bool = True,
               truth: bool = False) -> dict[str, Any]:
    """A job's progress, saved frames and logged motions in one snapshot, so that the page shows them together.

    While the job is unfinished, frames and motions are cut to its ``frames_done`` (the files may run a little
    ahead of the progress the store holds). With ``motions``, ``motion`` holds the rows from position ``since`` on
    (as ``/v1/jobs/{id}/motion`` gives them, plus ``pose``) and ``positions`` the top-view ``[x, z]`` of frames
    ``since`` on (frame 0 at the origin), so that a page asks only for what it has not seen. With ``truth``,
    ``ground_truth`` holds the top view of :func:`ground_truth_positions`.

    Where frames are saved, a running job's ``frames_done`` counts the frames saved (the masks are written beside
    the estimation, a frame or so behind the progress the store holds), so that progress, viewer and path agree."""
    frames = shown_frames(settings, job)
    done = job.frames_done
    if job.state not in TERMINAL_STATES and settings.save_frames:
        done = min(done, len(frames))
    answer: dict[str, Any] = {"state": job.state, "frames_done": done, "frames_total": job.frames_total,
                              "frames": frames}
    if motions:
        rows = job_paths(settings, job.id).motion_log.read(None if job.state in TERMINAL_STATES else done)
        since = max(0, min(since, len(rows)))
        answer.update(since=since, motion=rows[since:], positions=positions(rows)[since:])
    if truth:
        answer["ground_truth"] = ground_truth_positions(settings, job)
    return answer


def why_not_runnable(sequence_dir: Path, root: Path) -> str | None:
    """Why a job on this sequence folder cannot run, or None: it must lie inside the (resolved) data ``root``, as
    a path job's files must, and have both cameras of a pair (the reader's rule: ``image_0``/``image_1`` if
    ``image_0`` exists, else ``image_2``/``image_3``)."""
    if not sequence_dir.resolve().is_relative_to(root):
        return "outside the data root: a link to elsewhere, which path jobs may not follow"
    left, right = CAMERA_PAIRS["gray" if (sequence_dir / "image_0").is_dir() else "color"][:2]
    if not (sequence_dir / left).is_dir():
        return "no camera images (image_0/image_1 or image_2/image_3)"
    if not (sequence_dir / right).is_dir():
        return f"monocular: {left} without {right}, a job needs both cameras of a stereo pair"
    return None


def server_sequences(data_root: Path | None) -> list[dict[str, str | None]]:
    """KITTI-layout sequences a path job may name: ``ROOT[/A[/B]]/sequences/SS`` with a ``calib.txt``
    (``path`` relative to the data root, as ``JobCreate.path`` takes it; ``unusable`` says why a job on it cannot
    run, None when it can)."""
    if data_root is None or not data_root.is_dir():
        return []
    root = data_root.resolve()
    bases = [root]
    for child in sorted(p for p in root.iterdir() if p.is_dir() and p.name != "sequences"):
        bases.append(child)
        bases.extend(sorted(p for p in child.iterdir() if p.is_dir() and p.name != "sequences"))
    found: list[dict[str, str | None]] = []
    for base in bases:
        folder = base / "sequences"
        if not folder.is_dir():
            continue
        for seq in sorted(folder.iterdir()):
            if (seq / "calib.txt").is_file() and len(found) < MAX_LISTED_SEQUENCES:
                found.append({"path": base.relative_to(root).as_posix(), "sequence": seq.name,
                              "unusable": why_not_runnable(seq, root)})
    return found


LISTED_INPUTS = {"bag": "ROS bag", "euroc": "EuRoC folder"}  # what the form offers besides KITTI sequences


def why_input_cannot_run(path: Path, kind: str, root: Path) -> str | None:
    """Why a job on this bag or EuRoC folder cannot run, or None: it and its files must lie inside the (resolved)
    data ``root``, as a path job's files must, and a EuRoC folder needs both cameras (``mav0/cam0``, ``mav0/cam1``).
    What opening it finds (its image topics, CameraInfo) a submission reports."""
    parts = [path, *(p for p in path.iterdir() if not p.name.startswith("."))] if kind == "bag" and path.is_dir() \
        else [path]
    if any(not p.resolve().is_relative_to(root) for p in parts):
        return "outside the data root: a link to elsewhere, which path jobs may not follow"
    if kind == "euroc":
        mav0 = path if path.name == "mav0" else path / "mav0"
        if not (mav0 / "cam1").is_dir():
            return "monocular: mav0/cam0 without mav0/cam1, a job needs both cameras of a stereo pair"
    return None


def server_inputs(data_root: Path | None) -> list[dict[str, str | None]]:
    """ROS bags (a ROS 2 bag folder, a ``.bag``, an ``.mcap``) and EuRoC folders a path job may name: the data root
    itself or what lies up to two folders below it, never inside another input (``path`` relative to the data root,
    ``sequence`` None, ``kind`` and ``label`` what it is, ``unusable`` as for :func:`server_sequences`)."""
    from egomotion.data.inputs import input_kind

    if data_root is None or not data_root.is_dir():
        return []
    root = data_root.resolve()
    found: list[dict[str, str | None]] = []

    def visit(entry: Path, depth: int) -> None:
        if len(found) >= MAX_LISTED_SEQUENCES or (entry != root and entry.name.startswith(".")):
            return
        kind = input_kind(entry)
        if kind in LISTED_INPUTS:
            found.append({"path": entry.relative_to(root).as_posix(), "sequence": None, "kind": kind,
                          "label": LISTED_INPUTS[kind], "unusable": why_input_cannot_run(entry, kind, root)})
        elif kind is None and depth < 2 and entry.is_dir():
            for child in sorted(entry.iterdir()):
                visit(child, depth + 1)

    visit(root, 0)
    return found
