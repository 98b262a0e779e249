"""A job record as the API shows it (``egomotion.protocol.jobs.Job``): the API's and the dashboard's one view."""
from __future__ import annotations

from egomotion.protocol.jobs import Job, JobEvent, JobOptions, JobResults, JobTimings

from .store import JobRecord, as_utc, utcnow


def job_model(job: JobRecord) -> Job:
    """The API view of a record (no owner, no server paths). Its options are shown as stored: they were checked
    when the job was submitted, under the bounds of that time."""
    created, started, finished = as_utc(job.created_at), as_utc(job.started_at), as_utc(job.finished_at)
    queued_s = run_s = None
    if started is not None:
        queued_s = max((started - created).total_seconds(), 0.0)
        end = finished if finished is not None and job.state != "queued" else utcnow()
        run_s = job.run_s if job.run_s is not None else max((end - started).total_seconds(), 0.0)
    elif job.state == "queued":
        queued_s = max((utcnow() - created).total_seconds(), 0.0)
    fps = None
    if job.results and job.results.get("frames_per_second") is not None:
        fps = float(job.results["frames_per_second"])
    elif run_s and job.frames_done:
        fps = job.frames_done / run_s
    results = None
    if job.results is not None:
        results = JobResults(files=list(job.results.get("files", [])), frames=list(job.results.get("frames", [])),
                             has_metrics=bool(job.results.get("has_metrics")), model=job.results.get("model"),
                             adaptation=job.results.get("adaptation"), warnings=list(job.results.get("warnings", [])))
    return Job(
        id=job.id, state=job.state, source=job.source, sequence=job.sequence, input=job.input_kind or "kitti",
        options=JobOptions.model_construct(**job.options),
        created_at=created, updated_at=as_utc(job.updated_at), started_at=started, finished_at=finished,
        frames_done=job.frames_done, frames_total=job.frames_total, attempts=job.attempts,
        restarted=job.restarted, cancel_requested=job.cancel_requested, error=job.error,
        timings=JobTimings(queued_s=queued_s, run_s=run_s, frames_per_second=fps), results=results,
    )


def job_event(job: JobRecord) -> JobEvent:
    """A record's progress as one server-sent event's data."""
    return JobEvent(id=job.id, state=job.state, frames_done=job.frames_done, frames_total=job.frames_total,
                    error=job.error)
