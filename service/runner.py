"""What one job does: open its input (:mod:`service.job_input`), build the Estimator as the CLI does
(``EstimatorOptions``), run the main job; or adapt the learned model to the input (``task`` ``adapt``), or both,
one after the other (``adapt-estimate``, ``egomotion run --adapt-minutes``).

The files are those of ``egomotion run --mcap`` (``egomotion.pipeline.run_sequence`` writes them, and
``egomotion.foxglove.recording`` the ``run.mcap``), plus every frame's mask and depth (``frames/``) for the
per-frame endpoints; an ``adapt-estimate`` job's adaptation is in ``output/adapt``, as ``egomotion run`` writes
``OUT/adapt``.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from egomotion.estimator_options import EstimatorOptions
from egomotion.files import write_atomically
from egomotion.protocol.jobs import JobOptions
from egomotion.foxglove.recording import MCAP_NAME, McapRecording
from egomotion.settings.service import ServiceSettings

from .errors import hide_paths
from .frames import FrameStore, FrameWriter
from .job_input import JobInput, input_warnings
from .motion_log import MotionLog

if TYPE_CHECKING:
    from egomotion.train.adapt import AdaptResult

ProgressFn = Callable[[int, int, object], None]
ADAPTATION_FOLDER = "adapt"  # an adapt-estimate job's adaptation, under output/ (as egomotion run writes OUT/adapt)
ADAPTATION_FILES = ("model.ckpt", "adapt.json")  # what egomotion adapt writes that a job's results serve


@dataclass(frozen=True)
class JobPaths:
    """Where one job's files live under the results folder."""

    root: Path

    @property
    def input(self) -> Path:
        return self.root / "input"

    @property
    def output(self) -> Path:
        return self.root / "output"

    @property
    def frames(self) -> FrameStore:
        return FrameStore(self.root / "frames")

    @property
    def motion_log(self) -> MotionLog:
        """The motions so far, appended while the job runs (in ``frames/``, so a restarted attempt starts clean)."""
        return MotionLog(self.root / "frames" / "motions.jsonl")

    @property
    def adaptation(self) -> Path:
        """An ``adapt-estimate`` job's adaptation (``model.ckpt``, ``adapt.json``, the trainer's ``train/``)."""
        return self.output / ADAPTATION_FOLDER

    def adaptation_file(self, task: str, name: str) -> Path:
        """One of ``ADAPTATION_FILES`` of a job of ``task``: in ``output`` for ``adapt``, ``output/adapt`` for
        ``adapt-estimate`` (no such file for an ``estimate`` job: a path that does not exist)."""
        return (self.output if task == "adapt" else self.adaptation) / name

    @property
    def metrics_file(self) -> Path:
        """``metrics.json`` of a succeeded job (absent without ground truth)."""
        return self.output / "metrics.json"


def job_paths(settings: ServiceSettings, job_id: str) -> JobPaths:
    return JobPaths(settings.resolved_results_dir / job_id)


def remove_job_files(settings: ServiceSettings, job_id: str) -> None:
    """Delete a job's folder (input, output, frames), once its record is gone (retention or purge)."""
    shutil.rmtree(job_paths(settings, job_id).root, ignore_errors=True)


def input_root(settings: ServiceSettings, job_id: str, data_path: str | Path) -> Path:
    """The folder every file a job reads must stay in: its own upload folder, or the data root for a path job."""
    own = job_paths(settings, job_id).root.resolve()
    if Path(data_path).resolve().is_relative_to(own):
        return own
    if settings.data_root is None:
        raise ValueError("this server has no data root (EGOMOTION_DATA_ROOT) any more: the job's path is not served")
    return settings.data_root.resolve()


def job_input(settings: ServiceSettings, job_id: str, data_path: str | Path, sequence_name: str | None) -> JobInput:
    """A job's input as every part of the service opens it: confined to :func:`input_root` (each file checked as
    it is opened) and frames bounded by ``max_frame_pixels`` (from their headers)."""
    return JobInput.of_job(data_path, sequence_name, input_root(settings, job_id, data_path), settings.max_frame_pixels)


def open_job_sequence(settings: ServiceSettings, job_id: str, data_path: str | Path, sequence_name: str | None,
                      max_frames: int | None):
    """A job's input sequence (:func:`job_input`, opened), its first ``max_frames`` frames, an unreadable frame
    bridged over as ``egomotion run`` does."""
    return job_input(settings, job_id, data_path, sequence_name).open().truncated(max_frames)


def resolve_checkpoint(name: str | None, settings: ServiceSettings) -> str | None:
    """A job's checkpoint name -> a file inside ``models_dir`` (ValueError naming the problem otherwise)."""
    if name is None:
        return None
    if settings.models_dir is None:
        raise ValueError("this server has no models folder (EGOMOTION_MODELS_DIR): checkpoints cannot be chosen")
    base = settings.models_dir.resolve()
    path = (base / name).resolve()
    if not path.is_relative_to(base):
        raise ValueError(f"checkpoint {name!r} is outside the models folder")
    if not path.is_file():
        raise ValueError(f"checkpoint {name!r} not found in the models folder")
    return str(path)


def estimator_options(options: JobOptions, settings: ServiceSettings,
                      checkpoint_file: str | None = None) -> EstimatorOptions:
    """A job's API options as ``EstimatorOptions`` (the one conversion; the checkpoint name becomes its file,
    and the device is the server's ``device`` setting: a job does not choose where it runs). ``checkpoint_file``:
    a model the job wrote itself (its adapted one), used in place of ``options.checkpoint``."""
    checkpoint = checkpoint_file or resolve_checkpoint(options.checkpoint, settings)
    return EstimatorOptions.from_fields({**options.model_dump(), "device": settings.device, "checkpoint": checkpoint})


def build_estimator(options: JobOptions, settings: ServiceSettings):
    """The Estimator ``egomotion run`` would build with these options."""
    return estimator_options(options, settings).build()


def adapted_model_name(options: JobOptions, job_id: str) -> str:
    """The file name an adaptation job writes into the models folder."""
    return options.model_name or f"adapted-{job_id}.ckpt"


def adapt_model(job_id: str, data_path: str, sequence_name: str, options: JobOptions, settings: ServiceSettings,
                out: Path, progress: ProgressFn, should_cancel: Callable[[], bool]) -> "AdaptResult":
    """``egomotion adapt`` on the job's sequence for ``options.adapt_minutes``, from ``options.checkpoint`` (else
    the shipped model), written into ``out`` (``model.ckpt``, ``adapt.json``, ``train/``). Progress counts
    seconds of training (``frames_done`` / ``frames_total``), 0 first and the whole last; raises
    ``egomotion.odometry.Cancelled`` when ``should_cancel`` answers True (asked before each pair's pseudo-label and
    after every training step)."""
    from egomotion.odometry import Cancelled
    from egomotion.train.adapt import adapt
    from egomotion.train.teacher import LabellingCancelled

    # opened as every job is (a bad sequence fails here, before any training); the trainer then reads each file
    # itself, confined to the same root and bounded alike at the moment it opens it
    source = job_input(settings, job_id, data_path, sequence_name)
    source.open()
    total = max(1, round(options.adapt_minutes * 60))
    progress(0, total, None)
    reported = {"seconds": 0}
    cancelled = {"asked": False}

    def should_stop(seconds: float) -> bool:
        if int(seconds) > reported["seconds"]:
            reported["seconds"] = min(int(seconds), total)
            progress(reported["seconds"], total, None)
        cancelled["asked"] = should_cancel()
        return cancelled["asked"]

    try:
        result = adapt(data_path, source.sequence, out, options.adapt_minutes,
                       init=resolve_checkpoint(options.checkpoint, settings), should_stop=should_stop,
                       confine_to=input_root(settings, job_id, data_path), max_pixels=settings.max_frame_pixels)
    except LabellingCancelled:
        raise Cancelled(f"job {job_id} cancelled while its pseudo-labels were made") from None
    if cancelled["asked"]:
        raise Cancelled(f"job {job_id} cancelled during adaptation")
    progress(total, total, None)
    return result


def run_adapt_job(job_id: str, data_path: str, sequence_name: str, options: JobOptions, settings: ServiceSettings,
                  progress: ProgressFn, should_cancel: Callable[[], bool]) -> dict:
    """An ``adapt`` job: :func:`adapt_model` into the job's output, its checkpoint copied into the models folder
    under :func:`adapted_model_name`."""
    if settings.models_dir is None:
        raise ValueError("this server has no models folder (EGOMOTION_MODELS_DIR): an adaptation has nowhere to go")
    paths = job_paths(settings, job_id)
    shutil.rmtree(paths.output, ignore_errors=True)  # a restarted attempt starts clean
    result = adapt_model(job_id, data_path, sequence_name, options, settings, paths.output, progress, should_cancel)
    name = adapted_model_name(options, job_id)
    target = settings.models_dir / name
    write_atomically(target, lambda tmp: shutil.copyfile(result.checkpoint, tmp))  # never seen half-written
    files = sorted(p.name for p in paths.output.iterdir() if p.is_file())
    return {"files": files, "frames": [], "has_metrics": False, "model": name, "adaptation": result.to_dict()
            | {"checkpoint": name}}


def frontend_refusal(options: JobOptions) -> str | None:
    """Why an ``adapt-estimate`` job cannot run with these options' front end (None: it can, or it is no such
    job): it adapts the learned front end's model."""
    if options.task != "adapt-estimate" or options.frontend == "learned":
        return None
    return (f"task adapt-estimate adapts the learned front end's model: options.frontend must be learned, not "
            f"{options.frontend}")


def run_adapt_estimate_job(job_id: str, data_path: str, sequence_name: str, options: JobOptions,
                           settings: ServiceSettings, progress: ProgressFn, should_cancel: Callable[[], bool]) -> dict:
    """An ``adapt-estimate`` job, ``egomotion run --adapt-minutes`` as a job: :func:`adapt_model` into the job's
    own ``output/adapt`` (never the models folder), then :func:`run_estimate_job` with that checkpoint. Its
    ``results`` are an estimate job's plus ``adaptation`` (its ``checkpoint``: the file's name among the job's
    files). Progress counts the adaptation's seconds, then starts again at 0 of the frame pairs."""
    wrong_frontend = frontend_refusal(options)
    if wrong_frontend:  # refused at submission already; a record that got past it fails here, by name
        raise ValueError(wrong_frontend)
    paths = job_paths(settings, job_id)
    clear_attempt(paths)
    result = adapt_model(job_id, data_path, sequence_name, options, settings, paths.adaptation, progress,
                         should_cancel)
    results = run_estimate_job(job_id, data_path, sequence_name, options, settings, progress, should_cancel,
                               checkpoint_file=result.checkpoint, clear=False)
    adaptation_files = [f"{ADAPTATION_FOLDER}/{name}" for name in ADAPTATION_FILES]
    return results | {"files": sorted([*results["files"], *adaptation_files]),
                      "adaptation": result.to_dict() | {"checkpoint": f"{ADAPTATION_FOLDER}/{ADAPTATION_FILES[0]}"}}


def clear_attempt(paths: JobPaths) -> None:
    """Remove what an earlier attempt of the job wrote (output, frames): a restarted attempt starts clean."""
    for folder in (paths.output, paths.frames.folder):
        shutil.rmtree(folder, ignore_errors=True)


def run_job(job_id: str, data_path: str, sequence_name: str, options: JobOptions, settings: ServiceSettings,
            progress: ProgressFn, should_cancel: Callable[[], bool]) -> dict:
    """Run one job attempt from scratch, as its ``task`` says; returns the ``results`` record (files, frames,
    has_metrics, ...).

    Raises ``egomotion.odometry.Cancelled`` when ``should_cancel`` answers True, or the pipeline's errors."""
    if options.task == "adapt":
        return run_adapt_job(job_id, data_path, sequence_name, options, settings, progress, should_cancel)
    if options.task == "adapt-estimate":
        return run_adapt_estimate_job(job_id, data_path, sequence_name, options, settings, progress, should_cancel)
    return run_estimate_job(job_id, data_path, sequence_name, options, settings, progress, should_cancel)


def run_estimate_job(job_id: str, data_path: str, sequence_name: str, options: JobOptions, settings: ServiceSettings,
                     progress: ProgressFn, should_cancel: Callable[[], bool], checkpoint_file: str | None = None,
                     clear: bool = True) -> dict:
    """An ``estimate`` job: the trajectory of the job's sequence, the files ``egomotion run --mcap`` writes, plus
    the per-frame masks and depth; on the local or the Ray executor as the server says. ``checkpoint_file``: as
    :func:`estimator_options`; ``clear``: remove an earlier attempt's files first (False: the caller did, and has
    written into ``output`` since)."""
    from egomotion.pipeline import run_sequence

    paths = job_paths(settings, job_id)
    if clear:
        clear_attempt(paths)
    source = job_input(settings, job_id, data_path, sequence_name)
    sequence = source.open().truncated(options.max_frames)
    warnings = [hide_paths(w, settings, {paths.input: "<archive>"}) for w in input_warnings(sequence)]  # as `run`
    frames = paths.frames
    motions = paths.motion_log
    chosen = estimator_options(options, settings, checkpoint_file)
    if not clear:  # after an adaptation's seconds of training, the count starts again at 0 of the frame pairs
        progress(0, len(sequence) - 1, None)

    # frames are saved, and recorded into run.mcap (as `egomotion run --mcap` does; GET /v1/jobs/{id}/run.mcap),
    # beside the estimation, not in its way; a failed attempt leaves no run.mcap
    with FrameWriter(frames) as writer, \
            McapRecording(paths.output / MCAP_NAME, sequence, metadata={"job_id": job_id}) as recording:

        def save_frame(done: int, total: int, motion) -> None:
            motions.append(sequence.frame_indices[0] + done, motion)  # numbered as motion.csv numbers its rows
            if settings.save_frames:
                writer.save(sequence.frame_indices[done - 1], motion.inlier_mask, motion.depth, motion.valid_mask)
            recording.progress(done, total, motion)

        def on_frame(done: int, total: int, motion) -> None:
            save_frame(done, total, motion)
            progress(done, total, motion)

        if settings.executor == "ray":
            from .ray_executor import run_sequence_on_ray

            result = run_sequence_on_ray(sequence, source, chosen, paths.output, lengths=options.lengths,
                                         progress=progress, on_frame=save_frame, should_cancel=should_cancel,
                                         settings=settings)
        else:
            result = run_sequence(sequence, chosen.build(), paths.output, lengths=options.lengths,
                                  progress=on_frame, should_cancel=should_cancel)
    return {"files": sorted([*result.files, MCAP_NAME]), "frames": frames.frames(),
            "has_metrics": result.metrics is not None,
            "warnings": warnings,
            "frames_per_second": len(result.motions) / result.wall_s if result.wall_s > 0 else None}
