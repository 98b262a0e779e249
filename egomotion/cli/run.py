"""``egomotion run`` and ``egomotion demo``: the main job on a stereo sequence (any input of ``--data``)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..data.sample import sample_root
from . import CommandParsers, UserError, output_folder


def add_estimator_options(parser: argparse.ArgumentParser, local: bool = True) -> None:
    """Flags of ``egomotion.estimator_options.EstimatorOptions`` (run, worker, report, submit), made from its fields
    (``egomotion.cli.model_flags``: defaults and bounds are the model's). ``local=False`` leaves out where the
    Estimator runs (``RuntimeFields``: --device and the thread counts): for ``submit``, whose Estimator is the
    server's."""
    from ..estimator_options import EstimationFields, EstimatorOptions, RuntimeFields
    from .model_flags import add_model_flags

    names = list(EstimationFields.model_fields) + (list(RuntimeFields.model_fields) if local else [])
    add_model_flags(parser, EstimatorOptions, names)


def add_processes_option(parser: argparse.ArgumentParser) -> None:
    """``--processes``: how many processes share a batch run's frame pairs (``egomotion.odometry.processes``)."""
    from ..odometry import default_processes

    parser.add_argument("--processes", type=_positive_int, default=default_processes(),
                        help="processes that share the frame pairs (the learned front end on --device cuda runs "
                             "in one; default: one per core up to 8, here %(default)s)")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}")
    return value


def parse_lengths(text: str) -> list[float] | str:
    """``--lengths``: comma-separated metres, or one of ``LENGTH_NAMES`` (resolved against the ground truth by
    ``egomotion.evaluation.odometry.resolve_lengths``)."""
    from ..evaluation.odometry import LENGTH_NAMES

    if text.strip().lower() in LENGTH_NAMES:
        return text.strip().lower()
    try:
        lengths = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--lengths must be comma-separated metres, got {text!r}") from None
    if not lengths or any(v <= 0 for v in lengths):
        raise ValueError(f"--lengths must be positive metres, got {text!r}")
    return lengths


def add_input_options(parser: argparse.ArgumentParser) -> None:
    """``--data`` and the flags that pick what in it to read (``egomotion.data.inputs.open_input``)."""
    parser.add_argument("--data", required=True,
                        help="what to read: a KITTI odometry root (sequences/SS), a ROS 2 bag folder, a ROS 1 .bag, "
                             "an .mcap, a EuRoC folder (mav0/) or a stereo folder (left/, right/ + --calib); "
                             "docs/your-camera.md")
    parser.add_argument("--sequence", default=None,
                        help="KITTI sequence name, e.g. 06 (may be left out where the root holds one)")
    parser.add_argument("--calib", action="append", default=None, metavar="FILE",
                        help="a stereo folder's calibration: OpenCV stereo YAML/XML, Kalibr camchain, KITTI "
                             "calib.txt, or twice: left and right ROS camera_info YAML")
    parser.add_argument("--left-topic", default=None, help="a bag's left image topic (where it holds several pairs)")
    parser.add_argument("--right-topic", default=None, help="a bag's right image topic")


def open_input_from_args(args: argparse.Namespace, ground_truth: bool = True):
    """The sequence ``--data`` and its flags name, its input warnings printed (unpaired frames, rows that do not
    line up after rectification)."""
    from ..data.inputs import open_input
    from ..data.row_check import check_rows

    calib = [part for value in (args.calib or []) for part in value.split(",") if part]
    sequence = open_input(args.data, args.sequence, calib=calib or None, left_topic=args.left_topic,
                          right_topic=args.right_topic, ground_truth=ground_truth)
    for warning in sequence.meta.get("warnings", []):
        print(f"warning: {warning}", file=sys.stderr)
    check = check_rows(sequence)
    if check is not None and check.warning():
        print(f"warning: {check.warning()}", file=sys.stderr)
    return sequence


def _run(args: argparse.Namespace, estimator=None, title: str | None = None) -> None:
    """The main job: ``estimator`` (default: the one the estimator flags describe) over the sequence, results in
    ``args.out``, its summary printed by ``egomotion.cli.summary`` (``title``: its first line)."""
    from tqdm import tqdm

    from ..estimator_options import EstimatorOptions
    from ..pipeline import run_sequence
    from .summary import RunOutcome, print_outcome, skipped_frame_warnings

    sequence = open_input_from_args(args).truncated(args.max_frames)
    sequence.skip_unreadable = True  # one bad frame is reported and bridged over, not the end of the run
    if estimator is None and getattr(args, "adapt_minutes", None) is not None:
        args.checkpoint = _adapted_checkpoint(args)
    estimator = estimator or EstimatorOptions.from_args(args).build()
    bar = tqdm(total=len(sequence) - 1, unit="frame", desc=f"seq {sequence.sequence}", file=sys.stderr,
               disable=args.quiet)

    recording = _open_recording(args, sequence, estimator)

    def progress(done: int, total: int, motion) -> None:
        bar.update(1)
        bar.set_postfix(inliers=f"{motion.inlier_ratio:.2f}", status=motion.status, refresh=False)
        if recording is not None:
            recording.progress(done, total, motion)

    try:
        # the bar shows ratios only; a recording takes every pair's maps, in sequence order (one process)
        result = run_sequence(sequence, estimator, args.out, lengths=parse_lengths(args.lengths), progress=progress,
                              processes=args.processes if recording is None else 1,
                              progress_maps=recording is not None)
    except BaseException:
        if recording is not None:
            recording.abort()
        raise
    finally:
        bar.close()
    if recording is not None:
        result.files["run.mcap"] = str(recording.close())
    reasons = [None if m.ok else (m.reason or m.status) for m in result.motions]
    if not any(m.ok for m in result.motions):
        for warning in skipped_frame_warnings(reasons):
            print(warning, file=sys.stderr)
        reason = next((m.reason for m in result.motions if m.reason), "no reason given")
        raise UserError(f"no frame pair could be estimated (first reason: {reason}); output in {args.out}")
    frontend = estimator.frontend
    title = title or (f"sequence {sequence.sequence} of {args.data}, {len(sequence)} frames, {frontend.name} front end")
    print_outcome(RunOutcome(title=title, out=Path(args.out), reasons=reasons, seconds=result.wall_s,
                             metrics=result.metrics, files=result.files,
                             detail=f"{frontend.name} front end, model_id {frontend.model_id}"),
                  quiet=args.quiet, as_json=getattr(args, "json", False))


def _adapted_checkpoint(args: argparse.Namespace) -> str:
    """``--adapt-minutes``: the learned model (``--checkpoint``, else the shipped one) adapted to the sequence it is
    about to run on (:func:`egomotion.train.adapt.adapt`, no ground truth read), written to ``OUT/adapt``; its
    checkpoint's path."""
    from ..data.kitti import DatasetError
    from ..models.checkpoint import CheckpointError
    from ..train.adapt import adapt

    check_adapt_minutes(args)
    if args.calib or args.left_topic or args.right_topic:
        raise UserError("--adapt-minutes reads inputs that need no --calib or topic flags (egomotion adapt's)")
    try:
        result = adapt(args.data, args.sequence, Path(args.out) / "adapt", args.adapt_minutes, init=args.checkpoint,
                       progress=not args.quiet)
    except (DatasetError, CheckpointError, ValueError) as exc:
        raise UserError(str(exc)) from None
    print_adaptation(result.to_dict())
    return result.checkpoint


def check_adapt_minutes(args: argparse.Namespace) -> None:
    """``--adapt-minutes`` (of ``run`` and ``submit``) with what it needs: the learned front end and a positive
    duration; a ``UserError`` saying which is missing otherwise."""
    if args.frontend != "learned":
        raise UserError("--adapt-minutes adapts the learned front end's model: add --frontend learned")
    if args.adapt_minutes <= 0:
        raise UserError(f"--adapt-minutes must be > 0, got {args.adapt_minutes:g}")


def print_adaptation(figures: dict) -> None:
    """One line on stderr of what an adaptation did (``AdaptResult.to_dict()``, or a job's
    ``results.adaptation``)."""
    print(f"adapted the model to this sequence in {figures['seconds']:.0f} s ({figures['steps']} steps): "
          f"photometric loss {figures['photometric_before']:.4f} -> {figures['photometric_after']:.4f}, model_id "
          f"{figures['model_id']} (from {figures['initial_model_id']})", file=sys.stderr)


def _open_recording(args: argparse.Namespace, sequence, estimator):
    """``--mcap``: the run's :class:`egomotion.foxglove.recording.McapRecording` into ``OUT/run.mcap``, else None."""
    if not getattr(args, "mcap", False):
        return None
    from ..foxglove.recording import MCAP_NAME, McapRecording

    if args.processes > 1:
        print("note: --mcap records the frame pairs in order, so they run in one process", file=sys.stderr)
    return McapRecording(Path(args.out) / MCAP_NAME, sequence,
                         metadata={"frontend": estimator.frontend.name, "model_id": estimator.frontend.model_id})


def cmd_run(args: argparse.Namespace, estimator=None) -> int:
    _run(args, estimator)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    root = sample_root()
    if not root.is_dir():
        raise FileNotFoundError(f"bundled sample not found at {root}")
    _run(args, title="KITTI odometry 06, frames 0-50 (bundled sample), classical front end, exact refinement")
    return 0


def add_sequence_options(run: argparse.ArgumentParser) -> None:
    """What ``egomotion run`` (and a baseline's command line) runs on and writes: the input, output."""
    add_input_options(run)
    run.add_argument("--out", type=output_folder, required=True, help="output folder")
    run.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    run.add_argument("--lengths", default="auto",
                     help="t_rel segment lengths: metres, comma-separated, or 'kitti' (100,...,800), 'ours' "
                          "(10,...,50) or 'auto' (default: kitti for a ground-truth path of 200 m or more, else ours)")
    run.add_argument("--quiet", action="store_true", help="no progress bar, no list of the files written")
    run.add_argument("--json", action="store_true",
                     help="print the metrics as one JSON line (t_rel_percent, r_rel_deg_per_100m, ate_rmse_m, "
                          "path_length_ratio) instead of the summary")
    add_processes_option(run)


def add_adapt_minutes_option(parser: argparse.ArgumentParser, model: str) -> None:
    """``--adapt-minutes M`` (``run``; ``submit``, whose job does the same on the server)."""
    parser.add_argument("--adapt-minutes", type=float, default=None, metavar="M",
                        help=f"with --frontend learned: first adapt {model} to this very sequence for M minutes of "
                             f"self-supervised training (egomotion adapt; OUT/adapt/model.ckpt), then run it "
                             f"(docs/training.md, \"Adaptation\")")


def register(parsers: CommandParsers) -> None:
    run = parsers.root.add_parser(
        "run", help="estimate the trajectory of a stereo sequence (KITTI, ROS bag, EuRoC, stereo folder)")
    add_sequence_options(run)
    run.add_argument("--mcap", action="store_true",
                     help="also write OUT/run.mcap for Foxglove: images, inliers, depth, pose, path, /tf, ground "
                          "truth (docs/foxglove.md)")
    add_adapt_minutes_option(run, "the model (or --checkpoint)")
    add_estimator_options(run)
    run.set_defaults(func=cmd_run)

    demo = parsers.root.add_parser("demo", help="the main job on the bundled KITTI sample, no arguments needed")
    demo.add_argument("--out", type=output_folder, default="out/demo", help="output folder (default out/demo)")
    demo.add_argument("--quiet", action="store_true", help="no progress bar, no list of the files written")
    add_processes_option(demo)
    # no estimator flags: EstimatorOptions.from_args gives the defaults
    demo.set_defaults(func=cmd_demo, max_frames=None, lengths="auto", data=str(sample_root()), sequence="06",
                      calib=None, left_topic=None, right_topic=None)
