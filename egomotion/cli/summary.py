"""What ``egomotion run``, ``demo`` and ``submit`` print when a trajectory is done, whoever estimated it.

One voice for the three: the skipped frames, the pairs' count and time and the files written on stderr; on stdout a
readable summary (the metrics against the ground truth, where the results are) or, with ``--json``, the metrics as
one JSON line for scripts.
"""
from __future__ import annotations

import json
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

JSON_METRICS = ("t_rel_percent", "r_rel_deg_per_100m", "ate_rmse_m", "path_length_ratio")
# The no-estimate reasons the data layer (skipped_pair_reason) writes for a pair whose frame was skipped.
_SKIPPED_FRAME = re.compile(r"^frame \d+(?: skipped: |: no readable frame before it)")


@dataclass(frozen=True)
class RunOutcome:
    """A finished trajectory as the summary needs it: ``reasons`` holds each frame pair's no-estimate reason
    (None where the pair was estimated), ``metrics`` the ``metrics.json`` content (None without ground truth)."""

    title: str
    out: Path
    reasons: Sequence[str | None]
    seconds: float | None
    metrics: Mapping[str, Any] | None
    detail: str = ""
    files: Mapping[str, Path] = field(default_factory=dict)


def skipped_frame_warnings(reasons: Iterable[str | None]) -> list[str]:
    """One warning per frame that was skipped (unreadable) and bridged over, from the pairs' reasons."""
    return [f"warning: {reason}" for reason in reasons if reason and _SKIPPED_FRAME.match(reason)]


def metrics_json(metrics: Mapping[str, Any]) -> str:
    """The ``--json`` line: t_rel, r_rel, ATE and the path-length ratio (null where not measured)."""
    return json.dumps({name: metrics.get(name) for name in JSON_METRICS})


def _number(value: float | None, spec: str, unit: str) -> str:
    return "-" if value is None else f"{value:{spec}}{unit}"


def metrics_lines(metrics: Mapping[str, Any] | None) -> list[str]:
    """The metrics in words: t_rel, r_rel, ATE, the path-length ratio and the segments, and why t_rel and r_rel
    are missing where they are (a path shorter than the shortest segment)."""
    if metrics is None:
        return ["no ground-truth poses for this sequence: no t_rel, r_rel, ATE or path-length ratio"]
    lengths = metrics.get("lengths") or []
    line = (f"t_rel {_number(metrics.get('t_rel_percent'), '.2f', ' %')}   "
            f"r_rel {_number(metrics.get('r_rel_deg_per_100m'), '.2f', ' deg/100 m')}   "
            f"ATE {_number(metrics.get('ate_rmse_m'), '.3f', ' m')}   "
            f"path x{_number(metrics.get('path_length_ratio'), '.3f', '')} of the ground truth's")
    if lengths:
        line += f"   (segments {', '.join(f'{v:g}' for v in lengths)} m)"
    lines = [line]
    if metrics.get("t_rel_percent") is None:
        path, shortest = metrics.get("path_length_m"), min(lengths, default=None)
        if path is not None and shortest is not None and path <= shortest:
            lines.append(f"no t_rel or r_rel: they are measured over stretches of {shortest:g} m or more, and the "
                         f"ground-truth path is only {path:.1f} m (run more frames, or give shorter --lengths)")
        else:
            lines.append(f"no t_rel or r_rel: {metrics.get('reason') or 'no segment of the path could be measured'}")
    return lines


def summary_lines(outcome: RunOutcome) -> list[str]:
    """The readable summary: the title, the metrics, and where the trajectory, overlays, poses and metrics are."""
    out = outcome.out.resolve()
    lines = [outcome.title, *(f"  {line}" for line in metrics_lines(outcome.metrics))]
    if (out / "trajectory.png").is_file():
        lines.append(f"  trajectory plot: {out / 'trajectory.png'}")
    overlays = sorted(p.name for p in out.glob("inliers_*.png"))
    if overlays:
        lines.append(f"  inlier overlays: {', '.join(overlays)}")
    where = [f"{name}: {out / file}" for name, file in (("poses", "poses.txt"), ("metrics", "metrics.json"))
             if (out / file).is_file()]
    if where:
        lines.append(f"  {'   '.join(where)}")
    return lines


def timing_line(outcome: RunOutcome) -> str:
    """How many pairs, in how long, how many without an estimate, and what estimated them."""
    pairs, failed = len(outcome.reasons), sum(reason is not None for reason in outcome.reasons)
    line = f"{pairs} frame pairs"
    if outcome.seconds:
        line += f" in {outcome.seconds:.1f} s ({pairs / outcome.seconds:.1f} frames/s)"
    line += f", {failed} without estimate"
    return f"{line}; {outcome.detail}" if outcome.detail else line


def print_outcome(outcome: RunOutcome, *, quiet: bool = False, as_json: bool = False,
                  out: TextIO | None = None, err: TextIO | None = None) -> None:
    """Print a finished run: the skipped frames, the timing line and (unless ``quiet``) the files written on
    ``err``; the summary, or with ``as_json`` the metrics' JSON line (nothing without ground truth), on ``out``."""
    out, err = out or sys.stdout, err or sys.stderr
    for warning in skipped_frame_warnings(outcome.reasons):
        print(warning, file=err)
    print(timing_line(outcome), file=err)
    if not quiet:
        for path in outcome.files.values():
            print(f"  wrote {path}", file=err)
    if as_json:
        if outcome.metrics is not None:
            print(metrics_json(outcome.metrics), file=out)
        return
    print("\n".join(summary_lines(outcome)), file=out)
