"""The batch service's HTTP wire models (API ``/v1``): what the service answers and the SDK (``clients.http``)
reads, in one module both import.

Pure pydantic: importing it needs neither FastAPI nor the service. A job's estimator options are
``egomotion.estimator_options.EstimationFields``, so a job is bounded exactly as the Estimator it builds.
"""
from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from ..estimator_options import EstimationFields

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
TERMINAL_STATES: frozenset[str] = frozenset({"succeeded", "failed", "cancelled"})
SEQUENCE_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
MODEL_NAME_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$"


class JobOptions(EstimationFields):
    """How to estimate: the estimator's own options (``EstimationFields``: the flags of ``egomotion run``, with
    the same bounds), the frames and the t_rel lengths; or, with ``task`` ``adapt``, how to fine-tune the learned
    model on the sequence (``egomotion adapt``); or, with ``adapt-estimate``, both: the model adapted to the
    sequence, then the sequence estimated with it (``egomotion run --adapt-minutes``). Where a job runs (device,
    threads) is the server's choice."""

    model_config = ConfigDict(extra="forbid")

    task: Literal["estimate", "adapt", "adapt-estimate"] = Field(
        default="estimate", description="estimate the trajectory; adapt the learned model to the sequence "
                                        "(self-supervised; its result a checkpoint in the models folder); or "
                                        "adapt-estimate: adapt the learned model (frontend learned) to the sequence, "
                                        "then estimate with it (the adapted checkpoint stays in the job's results)")
    adapt_minutes: float = Field(default=5.0, gt=0, le=240, description="adapt, adapt-estimate: training minutes")
    model_name: str | None = Field(
        default=None, pattern=MODEL_NAME_PATTERN,
        description="adapt: the checkpoint's file name in the models folder, which later jobs name as "
                    "options.checkpoint (default adapted-<job id>.ckpt); an existing name is refused")
    # a job names a file of the server's models folder, never a path of its own
    checkpoint: str | None = Field(
        default=None, min_length=1, max_length=255, pattern=r"^[A-Za-z0-9_.][A-Za-z0-9_./-]*$",
        description="learned front end weights: a file name inside the server's models folder")
    max_frames: int | None = Field(default=None, ge=2, le=10_000_000, description="only the first N frames")
    lengths: Annotated[list[float], Field(min_length=1, max_length=32)] | Literal["auto", "kitti", "ours"] = Field(
        default="auto", description="t_rel segment lengths (m), or 'kitti' (100,...,800), 'ours' (10,...,50) or "
                                    "'auto': kitti for a ground-truth path of 200 m or more, else ours (as egomotion run)")

    @field_validator("lengths")
    @classmethod
    def _positive_lengths(cls, value: list[float] | str) -> list[float] | str:
        if not isinstance(value, str) and any(not (0 < v < 1e6) for v in value):
            raise ValueError("every length must be a positive number of metres below 1e6")
        return value


InputKind = Literal["kitti", "bag", "euroc", "stereo-folder"]  # what egomotion.data.inputs.input_kind names


class JobCreate(BaseModel):
    """A job on an input already on the server, under its data root: any input ``egomotion run --data PATH``
    reads without further flags (docs/your-camera.md)."""

    model_config = ConfigDict(extra="forbid")

    path: str = Field(min_length=1, max_length=1024,
                      description="relative to the server's data root: a KITTI odometry root (sequences/SS), a ROS 2 "
                                  "bag folder, a ROS 1 .bag, an .mcap file, a EuRoC folder (mav0/) or a stereo folder "
                                  "with its calibration file in it")
    sequence: str | None = Field(default=None, pattern=SEQUENCE_PATTERN,
                                 description="KITTI only: the sequence name, e.g. 06 (may be left out where the root "
                                             "holds one); not given for any other input")
    options: JobOptions = Field(default_factory=JobOptions)


class JobTimings(BaseModel):
    """Seconds spent queued and running (so far, for an unfinished job)."""

    queued_s: float | None = None
    run_s: float | None = None
    frames_per_second: float | None = None


class JobResults(BaseModel):
    """What a finished job left: output file names, frames with mask/depth, whether metrics exist."""

    files: list[str] = Field(default_factory=list)
    frames: list[int] = Field(default_factory=list, description="frame indices t served by /inliers and /depth")
    has_metrics: bool = False
    model: str | None = Field(default=None, description="adapt: the checkpoint written to the models folder")
    adaptation: dict | None = Field(default=None, description="adapt, adapt-estimate: photometric loss before/after, "
                                                              "steps, model ids, the checkpoint")
    warnings: list[str] = Field(default_factory=list,
                                description="what egomotion run warns of about the input: frames left out unpaired, "
                                            "rectified rows that do not line up (a calibration to check)")


class Job(BaseModel):
    """A sequence job as the API reports it."""

    id: str
    state: JobState
    source: Literal["upload", "path"]
    sequence: str = Field(description="the KITTI sequence, or the input's own name (a bag's, a EuRoC folder's)")
    input: InputKind = Field(default="kitti", description="what the input is: a KITTI root, a ROS bag (ROS 2 folder, "
                                                          ".bag, .mcap), a EuRoC folder or a stereo folder")
    options: JobOptions
    created_at: datetime
    updated_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    frames_done: int = 0
    frames_total: int | None = None
    attempts: int = Field(default=0, description="times a run of this job was started")
    restarted: bool = Field(default=False, description="a run was interrupted (service stopped) and started again")
    cancel_requested: bool = False
    error: str | None = None
    timings: JobTimings = Field(default_factory=JobTimings)
    results: JobResults | None = None


class JobList(BaseModel):
    """One page of jobs, newest first."""

    items: list[Job]
    total: int
    limit: int
    offset: int
    next_offset: int | None = None


class JobEvent(BaseModel):
    """One server-sent event: the job's progress."""

    id: str
    state: JobState
    frames_done: int
    frames_total: int | None
    error: str | None = None


class MotionRow(BaseModel):
    """One frame pair of ``motion.csv``: frame = index of frame t+1."""

    frame: int
    status: str
    inlier_ratio: float
    tx: float
    ty: float
    tz: float
    wx: float
    wy: float
    wz: float
    reason: str | None = None
    timings_ms: dict[str, float] = Field(default_factory=dict)


class OdometryMetrics(BaseModel):
    """``metrics.json`` (KITTI devkit t_rel/r_rel, ATE, RPE, drift); more keys pass through."""

    model_config = ConfigDict(extra="allow")

    t_rel_percent: float | None = None
    r_rel_deg_per_100m: float | None = None
    ate_rmse_m: float | None = None
    frames: int | None = None
    lengths: list[float] | None = None


class Problem(BaseModel):
    """An RFC 9457 problem document (``application/problem+json``)."""

    model_config = ConfigDict(extra="allow")

    type: str = "about:blank"
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
    field: str | None = Field(default=None, description="the request field at fault, e.g. options.size")
    errors: list[dict[str, Any]] | None = None
