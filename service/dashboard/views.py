"""What the pages show, computed from the same records and result files as ``/v1``: metric rows, the server's
sequences, a job's metrics."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..runner import job_paths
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


def server_sequences(data_root: Path | None) -> list[dict[str, str]]:
    """KITTI-layout sequences a path job may name: ``ROOT[/A[/B]]/sequences/SS`` with a ``calib.txt``
    (``path`` relative to the data root, as ``JobCreate.path`` takes it)."""
    if data_root is None or not data_root.is_dir():
        return []
    root = data_root.resolve()
    bases = [root]
    for child in sorted(p for p in root.iterdir() if p.is_dir() and p.name != "sequences"):
        bases.append(child)
        bases.extend(sorted(p for p in child.iterdir() if p.is_dir() and p.name != "sequences"))
    found: list[dict[str, str]] = []
    for base in bases:
        folder = base / "sequences"
        if not folder.is_dir():
            continue
        for seq in sorted(folder.iterdir()):
            if (seq / "calib.txt").is_file() and len(found) < MAX_LISTED_SEQUENCES:
                found.append({"path": base.relative_to(root).as_posix(), "sequence": seq.name})
    return found
