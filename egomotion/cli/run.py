"""``egomotion run`` and ``egomotion demo``: the main job on a KITTI sequence."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import CommandParsers, UserError, output_folder


def add_estimator_options(parser: argparse.ArgumentParser, local: bool = True) -> None:
    """Flags of ``egomotion.estimator_options.EstimatorOptions`` (run, worker, report, submit; defaults are the
    model's). ``local=False`` leaves out where the Estimator runs (--device, --torch-threads, --opencv-threads, --blas-threads): for ``submit``,
    whose Estimator is the server's."""
    from ..estimator_options import DEVICE_HELP, EstimatorOptions

    default = {name: field.default for name, field in EstimatorOptions.model_fields.items()}
    parser.add_argument("--frontend", default=default["frontend"], choices=["classical", "learned"])
    parser.add_argument("--checkpoint", default=default["checkpoint"], help="learned front end weights")
    parser.add_argument("--size", default=default["size"],
                        help=f"processing size WIDTHxHEIGHT or 'native' (default {default['size']})")
    parser.add_argument("--linear-only", action="store_true",
                        help="the paper's first-order motion field only (no exact SE(3) refinement; every pair on its "
                             "own, without the motion prior)")
    parser.add_argument("--no-motion-prior", dest="motion_prior", action="store_false",
                        help="estimate every frame pair on its own (by default the classical front end's flow is "
                             "guided by the previous pair's motion)")
    parser.add_argument("--window", type=int, default=default["window"],
                        help="windowed refinement: refine each pair's pose together with the pairs after it over "
                             f"the dense inliers' tracks, this many pairs (0: off; default {default['window']})")
    parser.add_argument("--hypotheses", type=int, default=default["hypotheses"],
                        help=f"RANSAC hypotheses (default {default['hypotheses']})")
    parser.add_argument("--threshold", type=float, default=default["threshold"],
                        help=f"RANSAC inlier threshold in px (default {default['threshold']:g})")
    parser.add_argument("--seed", type=int, default=default["seed"], help=f"RANSAC seed (default {default['seed']})")
    if local:
        parser.add_argument("--device", default=default["device"],
                            help=f"where the learned front end runs: {DEVICE_HELP} (default {default['device']})")
        parser.add_argument("--torch-threads", type=int, default=default["torch_threads"],
                            help=f"torch intra-op threads (default {default['torch_threads']})")
        parser.add_argument("--opencv-threads", type=int, default=default["opencv_threads"],
                            help=f"OpenCV threads, 0 = OpenCV's sequential mode (default {default['opencv_threads']})")
        parser.add_argument("--blas-threads", type=int, default=default["blas_threads"],
                            help=f"BLAS threads of numpy (default {default['blas_threads']})")


def add_processes_option(parser: argparse.ArgumentParser) -> None:
    """``--processes``: how many processes share a batch run's frame pairs (``egomotion.parallel``)."""
    from ..parallel import default_processes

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


def sample_root() -> Path:
    """The bundled KITTI sample (sequence 06, frames 0-50)."""
    return Path(__file__).resolve().parent.parent / "sample" / "kitti"


def _run(args: argparse.Namespace, data: Path, sequence_name: str, estimator=None, title: str | None = None) -> None:
    """The main job: ``estimator`` (default: the one the estimator flags describe) over the sequence, results in
    ``args.out``, its summary printed by ``egomotion.cli.summary`` (``title``: its first line)."""
    from tqdm import tqdm

    from ..data.kitti import open_kitti_sequence
    from ..estimator_options import EstimatorOptions
    from ..pipeline import run_sequence
    from .summary import RunOutcome, print_outcome, skipped_frame_warnings

    sequence = open_kitti_sequence(data, sequence_name).truncated(args.max_frames)
    sequence.skip_unreadable = True  # one bad frame is reported and bridged over, not the end of the run
    estimator = estimator or EstimatorOptions.from_args(args).build()
    bar = tqdm(total=len(sequence) - 1, unit="frame", desc=f"seq {sequence_name}", file=sys.stderr,
               disable=args.quiet)

    def progress(done: int, total: int, motion) -> None:
        bar.update(1)
        bar.set_postfix(inliers=f"{motion.inlier_ratio:.2f}", status=motion.status, refresh=False)

    try:
        result = run_sequence(sequence, estimator, args.out, lengths=parse_lengths(args.lengths), progress=progress,
                              processes=args.processes, progress_maps=False)  # the bar shows ratios only
    finally:
        bar.close()
    reasons = [None if m.ok else (m.reason or m.status) for m in result.motions]
    if not any(m.ok for m in result.motions):
        for warning in skipped_frame_warnings(reasons):
            print(warning, file=sys.stderr)
        reason = next((m.reason for m in result.motions if m.reason), "no reason given")
        raise UserError(f"no frame pair could be estimated (first reason: {reason}); output in {args.out}")
    frontend = estimator.frontend
    title = title or (f"sequence {sequence_name} of {data}, {len(sequence)} frames, {frontend.name} front end")
    print_outcome(RunOutcome(title=title, out=Path(args.out), reasons=reasons, seconds=result.wall_s,
                             metrics=result.metrics, files=result.files,
                             detail=f"{frontend.name} front end, model_id {frontend.model_id}"),
                  quiet=args.quiet, as_json=getattr(args, "json", False))


def cmd_run(args: argparse.Namespace, estimator=None) -> int:
    _run(args, Path(args.data), args.sequence, estimator)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    root = sample_root()
    if not root.is_dir():
        raise FileNotFoundError(f"bundled sample not found at {root}")
    _run(args, root, "06", title="KITTI odometry 06, frames 0-50 (bundled sample), classical front end, "
                                 "exact refinement")
    return 0


def add_sequence_options(run: argparse.ArgumentParser) -> None:
    """What ``egomotion run`` (and a baseline's command line) runs on and writes: data, sequence, output."""
    run.add_argument("--data", required=True, help="dataset ROOT (with sequences/SS and optional poses/SS.txt)")
    run.add_argument("--sequence", required=True, help="sequence name, e.g. 06")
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


def register(parsers: CommandParsers) -> None:
    run = parsers.root.add_parser("run", help="estimate the trajectory of a KITTI-layout sequence")
    add_sequence_options(run)
    add_estimator_options(run)
    run.set_defaults(func=cmd_run)

    demo = parsers.root.add_parser("demo", help="the main job on the bundled KITTI sample, no arguments needed")
    demo.add_argument("--out", type=output_folder, default="out/demo", help="output folder (default out/demo)")
    demo.add_argument("--quiet", action="store_true", help="no progress bar, no list of the files written")
    add_processes_option(demo)
    # no estimator flags: EstimatorOptions.from_args gives the defaults
    demo.set_defaults(func=cmd_demo, max_frames=None, lengths="auto")
