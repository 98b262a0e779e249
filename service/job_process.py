"""One job attempt in a process of its own, so that a job cannot take the API down with it.

A crash (a segfault in a native library, the kernel's OOM killer, SIGKILL) ends only the job's process: the
API process sees the pipe close, reports it, and carries on. The process also bounds the attempt's time: past
``job_timeout_s`` it is killed. Processes are forked from a forkserver that has imported the pipeline once
(``multiprocessing`` "forkserver": a clean, single-threaded parent, unlike the API process), so a job starts in
milliseconds. Progress comes back over a pipe; a cancel goes in as an event the job checks at every frame.
"""
from __future__ import annotations

import logging
import multiprocessing
import signal
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable

from egomotion.settings.service import ServiceSettings

log = logging.getLogger(__name__)

# imported once in the forkserver, so that no job pays for them (the front ends and matplotlib, which the
# pipeline imports only to write the plots, are the slow ones: ~1 s a job on 2 cores otherwise)
_PRELOAD = ["service.runner", "service.executor", "service.frames", "egomotion.pipeline",
            "egomotion.estimator_options", "egomotion.estimator", "egomotion.frontends",
            "egomotion.evaluation.odometry", "egomotion.evaluation.plots", "matplotlib.figure",
            "matplotlib.backends.backend_agg"]
_context: Any = None

# (frames done, frames total, the frame's latency in seconds; None for an adaptation's seconds of training)
ProgressFn = Callable[[int, int, "float | None"], None]


class JobAttemptError(Exception):
    """The job failed inside its process; the message is already the job record's ``error``."""


class JobProcessDied(Exception):
    """The job's process ended without an answer (crashed or killed); ``exitcode`` says how."""

    def __init__(self, exitcode: int | None) -> None:
        how = f"killed by signal {-exitcode}" if exitcode is not None and exitcode < 0 else f"exit code {exitcode}"
        super().__init__(f"the job's process died ({how})")
        self.exitcode = exitcode


class JobTimedOut(Exception):
    """The attempt ran past ``job_timeout_s`` and its process was killed."""


def context():
    """The forkserver context, its server importing the pipeline once (started on first use)."""
    global _context
    if _context is None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(_PRELOAD)
        _context = ctx
    return _context


def warm_up() -> None:
    """Start the forkserver now (in the dispatcher, before the first job) rather than in the first job's time."""
    from multiprocessing import forkserver

    context()
    forkserver.ensure_running()


@dataclass
class JobCall:
    """What the job process needs to run one attempt (all picklable)."""

    job_id: str
    data_path: str
    sequence: str
    options: dict
    settings: ServiceSettings


def run_in_process(call: JobCall, progress: ProgressFn, should_cancel: Callable[[], bool],
                   on_start: Callable[[int], None] | None = None) -> dict:
    """Run one attempt in a new process; returns its ``results`` record.

    Raises ``egomotion.pipeline.Cancelled``, :class:`JobAttemptError` (the job's own failure),
    :class:`JobProcessDied` or :class:`JobTimedOut`."""
    from egomotion.pipeline import Cancelled

    ctx = context()
    receiver, sender = ctx.Pipe(duplex=False)
    cancel = ctx.Event()
    process = ctx.Process(target=_child, args=(sender, cancel, call), name=f"egomotion-job-{call.job_id[:8]}",
                          daemon=True)
    process.start()
    sender.close()  # only the child writes: its end closing is how a crash is seen
    if on_start is not None:
        on_start(process.pid)
    timeout = call.settings.job_timeout_s
    deadline = None if timeout is None else time.monotonic() + timeout
    try:
        while True:
            if should_cancel():
                cancel.set()
            if deadline is not None and time.monotonic() > deadline:
                process.kill()
                raise JobTimedOut(f"the job ran longer than its time limit (job_timeout_s {timeout:g} s): stopped")
            if not receiver.poll(0.2):
                continue
            try:
                message = receiver.recv()
            except (EOFError, OSError):
                process.join(10)
                raise JobProcessDied(process.exitcode) from None
            kind = message[0]
            if kind == "progress":
                progress(*message[1:])
            elif kind == "succeeded":
                return message[1]
            elif kind == "cancelled":
                raise Cancelled(f"job {call.job_id} cancelled")
            else:
                raise JobAttemptError(message[1])
    finally:
        receiver.close()
        process.join(10)
        if process.is_alive():
            process.kill()
            process.join(5)


def _child(sender, cancel, call: JobCall) -> None:
    """In the job's process: run the attempt, sending progress and then one outcome."""
    # The API process decides when a job stops (cancel, shutdown): a terminal's Ctrl-C is not for this process.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from egomotion.logs import configure_logging, log_context
    from egomotion.pipeline import Cancelled

    from .executor import describe_error, is_user_error
    from .models import JobOptions
    from .runner import run_job

    configure_logging(call.settings.log_level, call.settings.log_json)

    def progress(done: int, total: int, motion) -> None:
        latency = None if motion is None else float(getattr(motion, "timings_ms", {}).get("total", 0.0)) / 1e3
        sender.send(("progress", done, total, latency))  # BrokenPipeError once the API is gone: the job ends

    with log_context(job_id=call.job_id):
        try:
            results = run_job(call.job_id, call.data_path, call.sequence, JobOptions(**call.options), call.settings,
                              progress, cancel.is_set)
            outcome: tuple = ("succeeded", results)
        except Cancelled:
            outcome = ("cancelled",)
        except Exception as exc:  # noqa: BLE001 - every failure is reported to the API process
            if not is_user_error(exc):
                log.error("job %s failed:\n%s", call.job_id, traceback.format_exc(), extra={"job_id": call.job_id})
            outcome = ("failed", describe_error(exc))
    try:
        sender.send(outcome)
        sender.close()
    except OSError:  # the API process is gone (killed): nobody to tell; its restart runs the job again
        pass
