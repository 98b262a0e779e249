"""``/v1/jobs/{id}/...``: a finished job's poses, per-frame motion, metrics, plots, masks, depth, MCAP recording
and adapted model."""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Literal

from fastapi import APIRouter, Depends, Path as PathParam, Query, Request
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, Response

from egomotion.pipeline import MOTION_CSV_FIELDS
from egomotion.protocol.jobs import MotionRow, OdometryMetrics

from ..deps import require_principal, service_context, visible_job
from ..errors import ProblemError
from ..openapi import problem_responses
from ..runner import job_paths
from ..security import Principal
from ..store import JobRecord

router = APIRouter(prefix="/v1/jobs/{job_id}", tags=["results"])
_PROBLEMS = problem_responses(404, 409, 422)
_PNG = {200: {"content": {"image/png": {}}, "description": "PNG image"}, **_PROBLEMS}
FrameIndex = PathParam(ge=0, le=10**9, description="frame index t (the left image the mask / depth lie on)")


def _finished(request: Request, job_id: str, principal: Principal) -> tuple[JobRecord, Path]:
    """The job and its output folder, if it succeeded; 409 saying why not otherwise."""
    ctx = service_context(request)
    job = visible_job(ctx, job_id, principal)
    if job.state != "succeeded":
        why = {"failed": f"it failed: {job.error}", "cancelled": "it was cancelled"}.get(
            job.state, f"it is {job.state} ({job.frames_done}/{job.frames_total} frames)")
        raise ProblemError(409, f"job {job_id} has no results: {why}", field="job_id", slug="results-not-ready",
                           state=job.state)
    return job, job_paths(ctx.settings, job.id).output


def _output_file(folder: Path, name: str, job_id: str) -> Path:
    path = folder / name
    if not path.is_file():
        raise ProblemError(404, f"job {job_id} has no {name}", field="job_id", slug="result-missing")
    return path


def parse_motion_csv(text: str) -> list[MotionRow]:
    """``motion.csv`` rows as models (the ``ms_*`` stage columns become ``timings_ms``)."""
    rows = []
    for row in csv.DictReader(io.StringIO(text)):
        timings = {k[3:]: float(v) for k, v in row.items() if k.startswith("ms_") and v not in ("", None)}
        base = {k: row[k] for k in MOTION_CSV_FIELDS}
        base["reason"] = base["reason"] or None
        rows.append(MotionRow(**base, timings_ms=timings))
    return rows


@router.get("/poses", response_class=PlainTextResponse, summary="Poses, KITTI format (12 numbers a line)",
            responses={200: {"content": {"text/plain": {}}}, **_PROBLEMS})
def poses(job_id: str, request: Request, principal: Principal = Depends(require_principal)) -> FileResponse:
    job, out = _finished(request, job_id, principal)
    return FileResponse(_output_file(out, "poses.txt", job.id), media_type="text/plain; charset=utf-8",
                        filename="poses.txt")


@router.get("/poses.tum", response_class=PlainTextResponse,
            summary="Poses, TUM format (timestamp tx ty tz qx qy qz qw, seconds on the input's clock)",
            responses={200: {"content": {"text/plain": {}}}, **_PROBLEMS})
def poses_tum(job_id: str, request: Request, principal: Principal = Depends(require_principal)) -> FileResponse:
    job, out = _finished(request, job_id, principal)
    return FileResponse(_output_file(out, "poses.tum", job.id), media_type="text/plain; charset=utf-8",
                        filename="poses.tum")


@router.get("/motion", summary="Per-frame motion, status, inlier ratio and timings (JSON or CSV)",
            responses={200: {"model": list[MotionRow], "content": {"text/csv": {}}}, **_PROBLEMS})
def motion(job_id: str, request: Request, principal: Principal = Depends(require_principal),
           format: Literal["json", "csv"] | None = Query(default=None, description="default: from Accept, else json"),
           ):
    job, out = _finished(request, job_id, principal)
    path = _output_file(out, "motion.csv", job.id)
    wanted = format or ("csv" if "text/csv" in request.headers.get("accept", "") else "json")
    if wanted == "csv":
        return FileResponse(path, media_type="text/csv; charset=utf-8", filename="motion.csv")
    rows = parse_motion_csv(path.read_text())
    return JSONResponse([r.model_dump(mode="json") for r in rows])


@router.get("/metrics", response_model=OdometryMetrics, summary="Odometry metrics (when ground truth came along)",
            responses=_PROBLEMS)
def metrics(job_id: str, request: Request, principal: Principal = Depends(require_principal)) -> FileResponse:
    job, _out = _finished(request, job_id, principal)
    path = job_paths(service_context(request).settings, job.id).metrics_file
    if not path.is_file():
        raise ProblemError(404, f"job {job.id} has no metrics: its sequence came without ground truth poses",
                           field="job_id", slug="no-ground-truth")
    json.loads(path.read_text())  # never serve a corrupt file as JSON
    return FileResponse(path, media_type="application/json", filename="metrics.json")


@router.get("/trajectory.png", summary="Trajectory plot (top view), with ground truth if known",
            response_class=FileResponse, responses=_PNG)
def trajectory(job_id: str, request: Request, principal: Principal = Depends(require_principal)) -> FileResponse:
    job, out = _finished(request, job_id, principal)
    return FileResponse(_output_file(out, "trajectory.png", job.id), media_type="image/png")


@router.get("/run.mcap", summary="The run as MCAP for Foxglove: images, inliers, depth, pose, path, /tf, ground truth",
            response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}},
                             "description": "MCAP file (docs/foxglove.md; layout: docs/foxglove-layout.json)"},
                       **_PROBLEMS})
def run_mcap(job_id: str, request: Request, principal: Principal = Depends(require_principal)) -> FileResponse:
    job, out = _finished(request, job_id, principal)
    return FileResponse(_output_file(out, "run.mcap", job.id), media_type="application/octet-stream",
                        filename="run.mcap")


@router.get("/adapt/{name}", summary="The adaptation's checkpoint (model.ckpt) or losses (adapt.json)",
            response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}, "application/json": {}},
                             "description": "model.ckpt (for options.checkpoint or egomotion run --checkpoint) or "
                                            "adapt.json"}, **_PROBLEMS})
def adaptation_file(job_id: str, request: Request, name: Literal["model.ckpt", "adapt.json"],
                    principal: Principal = Depends(require_principal)) -> FileResponse:
    """What an ``adapt-estimate`` job's adaptation wrote (``adapt/model.ckpt``, ``adapt/adapt.json`` among its
    files), or an ``adapt`` job's (its ``model.ckpt``, ``adapt.json``); 404 for any other job."""
    job, _out = _finished(request, job_id, principal)
    path = job_paths(service_context(request).settings, job.id).adaptation_file(job.options.get("task", "estimate"),
                                                                                 name)
    media = "application/json" if name.endswith(".json") else "application/octet-stream"
    return FileResponse(_output_file(path.parent, name, job.id), media_type=media, filename=name)


def job_sequence(request: Request, job: JobRecord):
    """The job's input sequence (its frames only: ``max_frames`` applied; confined as the job was); a 404
    problem once it is gone."""
    from ..runner import open_job_sequence

    try:
        return open_job_sequence(service_context(request).settings, job.id, job.data_path, job.sequence,
                                 job.options.get("max_frames"))
    except (ValueError, OSError) as exc:
        raise ProblemError(404, f"the input of job {job.id} is no longer readable: {type(exc).__name__}",
                           field="job_id", slug="input-gone") from None


@router.get("/ground-truth", response_class=PlainTextResponse,
            summary="Ground-truth poses of the job's frames, KITTI format, rebased to start at the identity",
            responses={200: {"content": {"text/plain": {}}}, **_PROBLEMS})
def ground_truth(job_id: str, request: Request, principal: Principal = Depends(require_principal)) -> Response:
    """What the metrics and the trajectory plot compare the estimate with (any state: it is input, not result)."""
    from egomotion.pipeline import rebased_ground_truth
    from egomotion.poses import format_kitti_pose

    job = visible_job(service_context(request), job_id, principal)
    gt = rebased_ground_truth(job_sequence(request, job))
    if gt is None:
        raise ProblemError(404, f"job {job.id} has no ground truth: its sequence came without poses",
                           field="job_id", slug="no-ground-truth")
    return Response("".join(format_kitti_pose(p) + "\n" for p in gt), media_type="text/plain; charset=utf-8")


def _frame_job(request: Request, job_id: str, principal: Principal, frame: int):
    ctx = service_context(request)
    job = visible_job(ctx, job_id, principal)
    paths = job_paths(ctx.settings, job.id)
    if not paths.frames.mask_path(frame).is_file():
        known = (job.results or {}).get("frames") or paths.frames.frames()
        if known:
            span = f"frames {known[0]}..{known[-1]}"
        elif not ctx.settings.save_frames:
            span = "this server keeps no per-frame masks or depth: save_frames is false"
        else:
            span = "no frames yet"
        raise ProblemError(404, f"job {job.id} has no frame {frame} ({span})", field="frame", slug="frame-not-found")
    return job, paths


@router.get("/inliers/{frame}.png", summary="Inlier mask of frame t over its left image",
            response_class=FileResponse, responses=_PNG)
def inliers(job_id: str, request: Request, frame: int = FrameIndex,
            principal: Principal = Depends(require_principal)) -> FileResponse:
    """Green: RANSAC inliers, red: outliers (drawn by the same function as ``egomotion run``'s overlays)."""
    ctx = service_context(request)
    job = visible_job(ctx, job_id, principal)
    # one of the run's own overlays (listed in results.files): served as written, saved frames or not
    written = job_paths(ctx.settings, job.id).output / f"inliers_{frame:06d}.png"
    if written.is_file():
        return FileResponse(written, media_type="image/png")
    job, paths = _frame_job(request, job_id, principal, frame)
    sequence = job_sequence(request, job)
    try:
        left = sequence.frame(sequence.frame_indices.index(frame)).left
    except (ValueError, OSError) as exc:
        raise ProblemError(404, f"the input of job {job.id} is no longer readable: {type(exc).__name__}",
                           field="job_id", slug="input-gone") from None
    return FileResponse(paths.frames.overlay(frame, left), media_type="image/png")


@router.get("/depth/{frame}.png", summary="Depth of frame t: 16-bit PNG, metres x 256 (KITTI), 0 = invalid",
            response_class=FileResponse, responses=_PNG)
def depth(job_id: str, request: Request, frame: int = FrameIndex,
          principal: Principal = Depends(require_principal)) -> FileResponse:
    _job, paths = _frame_job(request, job_id, principal, frame)
    return FileResponse(paths.frames.depth_path(frame), media_type="image/png")
