"""``egomotion router``, ``egomotion worker`` and ``egomotion stream``: the live face over zenoh (docs/streaming.md)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import CommandParsers, output_folder
from .run import add_estimator_options, add_input_options, open_input_from_args


def add_foxglove_option(parser: argparse.ArgumentParser, what: str) -> None:
    """``--foxglove [HOST:PORT]``: Foxglove's live WebSocket server with ``what`` (egomotion.foxglove.live)."""
    from ..foxglove.address import DEFAULT_ADDRESS

    parser.add_argument("--foxglove", nargs="?", const=DEFAULT_ADDRESS, default=None, metavar="HOST:PORT",
                        help=f"watch {what} live in Foxglove: run its WebSocket server on HOST:PORT "
                             f"(default {DEFAULT_ADDRESS}; docs/foxglove.md)")


def _add_zenoh_options(parser: argparse.ArgumentParser, listen: bool = False) -> None:
    parser.add_argument("--config", default=None, help="egomotion settings file (TOML or JSON)")
    parser.add_argument("--zenoh-config", default=None, help="a zenoh JSON5 config file, applied first")
    if listen:
        parser.add_argument("--listen", action="append", default=None,
                            help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
        parser.add_argument("--connect", action="append", default=None,
                            help="another router to join (repeatable; default none)")
    else:
        parser.add_argument("--connect", action="append", default=None,
                            help="router endpoint (repeatable; default tcp/127.0.0.1:7447)")


def _zenoh_flags(args: argparse.Namespace) -> dict:
    flags = {"zenoh_config_file": args.zenoh_config}
    if getattr(args, "listen", None):
        flags["zenoh_listen"] = args.listen
    if getattr(args, "connect", None):
        flags["zenoh_connect"] = args.connect
    if getattr(args, "log_level", None):
        flags["log_level"] = args.log_level
    return flags


def _stop_on_signals():
    """A threading.Event set by SIGINT / SIGTERM (so that docker stop ends the command cleanly)."""
    import signal
    import threading

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def cmd_router(args: argparse.Namespace) -> int:
    from ..logs import configure_logging
    from ..settings import load_settings
    from ..settings.streaming import RouterSettings
    from ..transport import start_router

    settings = load_settings(RouterSettings, args.config, **_zenoh_flags(args))
    configure_logging(settings.log_level, settings.log_json)
    stop = _stop_on_signals()
    with start_router(settings=settings):  # logs "zenoh router listening on ..."
        while not stop.wait(0.5):
            pass
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    from worker.worker import run_worker

    from ..logs import configure_logging
    from ..settings import load_settings
    from ..settings.streaming import WorkerSettings

    flags = _zenoh_flags(args)
    # estimator flags left at their defaults do not override a config file or the environment
    from ..estimator_options import EstimatorOptions

    for name, field in EstimatorOptions.model_fields.items():
        value = getattr(args, name)
        if value != field.default:
            flags[name] = value
    flags.update(worker_id=args.worker_id, behind_policy=args.behind, max_queue=args.max_queue,
                 max_vehicles=args.max_vehicles,
                 max_frame_bytes=None if args.max_frame_mb is None else int(args.max_frame_mb * 1024 * 1024),
                 connect_wait_s=args.connect_wait, foxglove=args.foxglove)
    settings = load_settings(WorkerSettings, args.config, **flags)
    configure_logging(settings.log_level, settings.log_json)
    return run_worker(settings, _stop_on_signals())  # logs "worker serving ..." once it is


def cmd_stream(args: argparse.Namespace) -> int:
    from clients.replay import replay_sequence

    from ..logs import configure_logging
    from ..settings import load_settings
    from ..settings.streaming import StreamSettings

    flags = _zenoh_flags(args)
    flags.update(vehicle_id=args.vehicle, image_encoding=args.encoding, send_size=args.send_size,
                 result_timeout_s=args.timeout, worker_wait_s=args.worker_wait, foxglove=args.foxglove)
    settings = load_settings(StreamSettings, args.config, **flags)
    configure_logging(settings.log_level, settings.log_json)
    # the ground truth only where the live Foxglove view draws it
    sequence = open_input_from_args(args, ground_truth=settings.foxglove is not None).truncated(args.max_frames)
    server = None if settings.foxglove is None else _start_foxglove(settings.foxglove, sequence)
    try:
        summary = replay_sequence(sequence, settings, Path(args.out), rate_hz=args.rate, quiet=args.quiet,
                                  on_result=None if server is None else _foxglove_view(server, sequence))
    finally:
        if server is not None:
            server.stop()
    print(summary.describe(), file=sys.stderr)
    for path in summary.files:
        print(f"  wrote {path}", file=sys.stderr)
    return 0 if summary.answered else 1


def _start_foxglove(address: str, sequence):
    """The vehicle's live Foxglove server (with a ground-truth channel where the sequence has one)."""
    from ..foxglove.live import LiveServer
    from . import UserError

    try:
        server = LiveServer(address, name="egomotion stream", ground_truth=sequence.gt_poses is not None)
    except OSError as exc:
        raise UserError(str(exc)) from None
    print(f"Foxglove live server on ws://{server.address} (open it in Foxglove: Open connection)", file=sys.stderr,
          flush=True)
    return server


def _foxglove_view(server, sequence):
    """``replay_sequence``'s result callback: each answered pair on the live server's unprefixed channels, with
    the pair's first left image read again from the sequence and the ground truth of its frame."""
    import logging

    from ..foxglove.live import pair_from_result
    from ..images import ImageError
    from ..pipeline import rebased_ground_truth

    truth = rebased_ground_truth(sequence)

    def show(result) -> None:
        first = result.header.prev_seq
        try:
            left = None if first is None else sequence.frame(first, right=False).left
            pair = pair_from_result(result.message, left, None if truth is None else truth[result.seq])
            if pair is not None:
                server.log("", pair)
        except (ImageError, ValueError, RuntimeError) as exc:  # a viewer's trouble must not stop the stream
            logging.getLogger("egomotion.stream").warning("could not show frame %s in Foxglove: %s", result.seq, exc)

    return show


def register(parsers: CommandParsers) -> None:
    router = parsers.root.add_parser("router", help="run a zenoh router (the embedded default deployment)")
    _add_zenoh_options(router, listen=True)
    router.set_defaults(func=cmd_router)

    worker = parsers.root.add_parser("worker", help="serve stereo frames from zenoh with the estimator")
    _add_zenoh_options(worker)
    add_estimator_options(worker)
    worker.add_argument("--worker-id", default=None, help="unique worker id (default host-pid-random)")
    worker.add_argument("--behind", choices=["newest", "queue"], default=None,
                        help="when behind: skip to the newest frame (default) or process every frame in order")
    worker.add_argument("--max-queue", type=int, default=None, help="pending frames per vehicle (default 16)")
    worker.add_argument("--max-vehicles", type=int, default=None,
                        help="serve at most this many vehicles (default 256)")
    worker.add_argument("--max-frame-mb", type=float, default=None, help="reject larger frame messages (default 16)")
    worker.add_argument("--connect-wait", type=float, default=None,
                        help="seconds to keep retrying to reach the router at start (default 30)")
    add_foxglove_option(worker, "the vehicles this worker serves")
    worker.set_defaults(func=cmd_worker)

    stream = parsers.root.add_parser("stream", help="replay a recording (KITTI, ROS bag, EuRoC, stereo folder) as a "
                                                    "vehicle through the workers")
    _add_zenoh_options(stream)
    add_input_options(stream)
    stream.add_argument("--out", type=output_folder, required=True, help="output folder (poses.txt, stream.csv)")
    stream.add_argument("--rate", type=float, default=None,
                        help="frames per second to publish (default: lockstep, each frame after the previous answer)")
    stream.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    stream.add_argument("--vehicle", default=None, help="vehicle id (default vehicle-1)")
    stream.add_argument("--encoding", choices=["png", "jpeg", "raw"], default=None, help="image encoding (default png)")
    stream.add_argument("--send-size", default=None, help="resize on the vehicle before sending, e.g. 448x128")
    stream.add_argument("--timeout", type=float, default=None, help="seconds to wait for each result (default 10)")
    stream.add_argument("--worker-wait", type=float, default=None, help="seconds to wait for a worker (default 10)")
    stream.add_argument("--quiet", action="store_true", help="no progress bar")
    add_foxglove_option(stream, "this vehicle's results")
    stream.set_defaults(func=cmd_stream)
