"""``egomotion serve`` (batch API + embedded zenoh router + a stream worker) and ``egomotion submit``."""
from __future__ import annotations

import argparse
import sys
import uuid
from pathlib import Path

from . import CommandParsers, UserError, output_folder
from .run import add_adapt_minutes_option, add_estimator_options, check_adapt_minutes, parse_lengths, print_adaptation
from .streaming import add_foxglove_option
from .summary import RunOutcome, print_outcome

DEFAULT_ZENOH_LISTEN = "tcp/127.0.0.1:7447"


def _connect_endpoint(listen: str) -> str:
    """Where a local worker reaches a router listening on ``listen`` (0.0.0.0 -> 127.0.0.1)."""
    proto, _, rest = listen.partition("/")
    host, _, port = rest.rpartition(":")
    if host in ("0.0.0.0", "[::]", ""):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


def cmd_serve(args: argparse.Namespace) -> int:
    import threading

    from service.__main__ import serve_api, settings_from_args

    from ..logs import configure_logging
    from ..settings import SettingsError, load_settings

    try:
        settings = settings_from_args(args)
    except SettingsError as exc:
        raise UserError(str(exc)) from None
    configure_logging(settings.log_level, settings.log_json)
    if args.no_stream:
        serve_api(settings)
        return 0

    from worker.supervisor import WorkerSupervisor

    from ..security.acl import embedded_acl
    from ..settings.streaming import WorkerSettings
    from ..transport import start_router

    listen = args.zenoh_listen or [DEFAULT_ZENOH_LISTEN]
    try:
        worker_settings = load_settings(WorkerSettings, args.config, zenoh_connect=[_connect_endpoint(listen[0])],
                                        log_level=settings.log_level, device=args.device,  # --device: both
                                        foxglove=args.foxglove)
    except SettingsError as exc:
        raise UserError(str(exc)) from None
    stop = threading.Event()

    # Its worker runs in the router's own session, so every client is a vehicle: none may declare a worker token,
    # publish a result or read the admin space (security.acl.embedded_acl; certificates: `egomotion secure-zenoh`).
    protocols = {endpoint.split("/", 1)[0] for endpoint in listen}
    with start_router(listen, access_control=embedded_acl(protocols)) as router:
        print(f"zenoh router listening on {', '.join(router.listen)}", file=sys.stderr, flush=True)
        # restarted whenever it stops (a stalled processing loop, a failure); /readyz says whether one serves
        supervisor = WorkerSupervisor(worker_settings, stop, session=router.session).start()

        def stream_worker_check():
            from service.models import Check

            ok, reason = supervisor.check()
            return Check(ok=ok, reason=reason)

        def stop_stream() -> None:  # in the API's shutdown, before uvicorn re-raises SIGTERM
            stop.set()
            supervisor.join(timeout=15)
            router.close()

        try:
            serve_api(settings, extra_checks={"stream_worker": stream_worker_check}, on_shutdown=stop_stream,
                      zenoh_session=router.session)  # the dashboard's live vehicles panel listens on it
        finally:
            stop_stream()
    if supervisor.restarts:
        print(f"egomotion serve: the stream worker was restarted {supervisor.restarts} time(s), last: "
              f"{supervisor.last_failure}", file=sys.stderr)
    return 0


def cmd_submit(args: argparse.Namespace) -> int:
    import httpx

    from pydantic import ValidationError

    from clients.http import ApiError, EgomotionClient, JobFailed

    from ..estimator_options import EstimationFields, validation_message
    from ..protocol.jobs import JobOptions
    from .model_flags import flag_name

    # --adapt-minutes: the job adapts the model to its input, then runs it, as `egomotion run --adapt-minutes`
    adapting = {} if args.adapt_minutes is None else {"task": "adapt-estimate", "adapt_minutes": args.adapt_minutes}
    if adapting:
        check_adapt_minutes(args)
    try:  # the flags of add_estimator_options, checked by the job's own model before anything is sent
        options = JobOptions(**{name: getattr(args, name) for name in EstimationFields.model_fields},
                             max_frames=args.max_frames, lengths=parse_lengths(args.lengths), **adapting)
    except ValidationError as exc:
        raise UserError(validation_message(exc, flag_name)) from None
    key = args.idempotency_key or uuid.uuid4().hex  # a retried submit (network error) never runs twice
    try:
        with EgomotionClient(args.server, timeout=args.http_timeout) as client:
            if args.server_path:
                job = client.submit_path(args.data, args.sequence, options, idempotency_key=key)
            else:
                job = client.submit_folder(Path(args.data), args.sequence, options, idempotency_key=key)
            print(f"job {job.id} {job.state} ({job.frames_total} frame pairs)", file=sys.stderr, flush=True)
            job = client.wait(job.id, progress=not args.quiet, timeout=args.timeout)
            files = client.download_results(job.id, args.out)
            rows = client.motion(job.id)
            metrics = client.metrics(job.id) if job.results and job.results.has_metrics else None
    except ApiError as exc:
        hint = ""
        if exc.status == 401:  # the one setting a newcomer has to know
            hint = (" (set EGOMOTION_API_KEY to a key the server accepts: one of its EGOMOTION_API_KEYS, or the "
                    "admin key `egomotion serve` printed at start)")
        raise UserError(f"{exc}{hint}") from None
    except JobFailed as exc:
        raise UserError(str(exc)) from None
    except TimeoutError as exc:
        raise UserError(f"{exc}; the job goes on on the server") from None
    except (httpx.TransportError, httpx.InvalidURL) as exc:  # no server there, bad URL, network down
        where = client.server if "client" in locals() else args.server
        raise UserError(f"cannot reach the batch server {where}: {type(exc).__name__}: {exc}") from None
    if job.results and job.results.adaptation:
        print_adaptation(job.results.adaptation)
    frames = (metrics.frames if metrics is not None and metrics.frames else len(rows) + 1)
    print_outcome(RunOutcome(title=f"sequence {args.sequence} of {args.data}, {frames} frames, "
                                   f"{job.options.frontend} front end (job {job.id} on {client.server})",
                             out=Path(args.out), reasons=[None if r.status == "ok" else (r.reason or r.status)
                                                          for r in rows],
                             seconds=job.timings.run_s, metrics=metrics.model_dump() if metrics else None,
                             files=files, detail=f"attempts {job.attempts}"),
                  quiet=args.quiet, as_json=args.json)
    return 0


def register(parsers: CommandParsers) -> None:
    from service.__main__ import add_service_options

    serve = parsers.root.add_parser(
        "serve", help="the batch API with an embedded zenoh router and a stream worker (no other server needed)")
    add_service_options(serve)
    serve.add_argument("--zenoh-listen", action="append", default=None,
                       help=f"embedded router endpoint (repeatable; default {DEFAULT_ZENOH_LISTEN})")
    serve.add_argument("--no-stream", action="store_true", help="the HTTP API only (no zenoh router, no worker)")
    add_foxglove_option(serve, "the vehicles its stream worker serves")
    serve.set_defaults(func=cmd_serve)

    submit = parsers.root.add_parser("submit", help="run an input on a batch server; writes what `run` writes")
    submit.add_argument("--server", default=None, help="service URL (default $EGOMOTION_SERVER or "
                                                       "http://127.0.0.1:8000); key from $EGOMOTION_API_KEY")
    submit.add_argument("--data", required=True,
                        help="what to run, uploaded: a KITTI odometry root (its sequence's frames), a ROS 2 bag "
                             "folder, a ROS 1 .bag, an .mcap, a EuRoC folder or a stereo folder with its calibration "
                             "file in it (their files as they are); or a path under the server's data root with "
                             "--server-path")
    submit.add_argument("--sequence", default=None,
                        help="KITTI sequence name, e.g. 06 (may be left out where the root holds one; none for any "
                             "other input)")
    submit.add_argument("--out", type=output_folder, required=True, help="output folder")
    submit.add_argument("--server-path", action="store_true",
                        help="--data is a path under the server's data root: nothing is uploaded")
    submit.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    submit.add_argument("--lengths", default="auto", help="t_rel segment lengths, as `egomotion run --lengths`")
    submit.add_argument("--idempotency-key", default=None, help="retry-safe key (default: a fresh one)")
    submit.add_argument("--timeout", type=float, default=None, help="give up waiting after this many seconds")
    submit.add_argument("--http-timeout", type=float, default=300.0, help="seconds per HTTP request (uploads)")
    submit.add_argument("--quiet", action="store_true", help="no progress bar, no list of the files written")
    submit.add_argument("--json", action="store_true", help="print the metrics as one JSON line, as `egomotion run "
                                                            "--json`, instead of the summary")
    add_adapt_minutes_option(submit, "the model (or --checkpoint, a file of the server's models folder)")
    add_estimator_options(submit, local=False)  # the server chooses its device
    submit.set_defaults(func=cmd_submit)
