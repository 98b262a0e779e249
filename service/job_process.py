"""One job attempt in a process of its own, so that a job cannot take the API down with it.

A crash (a segfault in a native library, the kernel's OOM killer, SIGKILL) ends only the job's process: the
API process sees the pipe close, reports it, and carries on. The process also bounds the attempt's time: past
``job_timeout_s`` it is killed. Processes are forked from a forkserver that has imported the pipeline once
(``multiprocessing`` "forkserver": a clean, single-threaded parent, unlike the API process), so a job starts in
milliseconds. Progress comes back over a pipe; a cancel goes in as an event the job checks at every frame.

A fresh process is still cold (its first frame runs slower: thread pools, allocator, caches), so the next job's
process is started ahead, when a slot goes idle: a *standby* that warms itself up on the bundled sample
(``service.job_preload.warm_process``), then waits for its job. Each job still gets a process of its own, used
once; a job that finds no standby ready starts a fresh one, as before.
"""
from __future__ import annotations

import logging
import multiprocessing
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable

from egomotion.settings.service import ServiceSettings

from .job_errors import JobAttemptError, JobProcessDied, JobTimedOut, describe_error, is_user_error

log = logging.getLogger(__name__)

# the forkserver imports and warms up what every job uses, once (see service.job_preload)
_PRELOAD = ["service.job_preload"]
_context: Any = None

# (frames done, frames total, the frame's latency in seconds; None for an adaptation's seconds of training)
ProgressFn = Callable[[int, int, "float | None"], None]


def context():
    """The forkserver context, its server importing the pipeline once (started on first use)."""
    global _context
    if _context is None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(_PRELOAD)
        _context = ctx
    return _context


def warm_up(settings: ServiceSettings) -> None:
    """Start the forkserver now (in the dispatcher, before the first job) rather than in the first job's time,
    and one standby job process per executor slot (``concurrency``) for the first jobs."""
    from multiprocessing import forkserver

    context()
    forkserver.ensure_running()
    _standbys.open()
    for _ in range(settings.concurrency):
        _standbys.put(_JobProcess.start(warm=settings), settings.concurrency)


def standby_pids() -> list[int]:
    """The process ids of the job processes waiting for a job, oldest (the next to get one) first."""
    with _standbys.lock:
        return [job_process.process.pid for job_process in _standbys.waiting]


def close_standbys() -> None:
    """End the job processes waiting for a job (the executor is stopping)."""
    for job_process in _standbys.close():
        job_process.discard()


@dataclass
class JobCall:
    """What the job process needs to run one attempt (all picklable)."""

    job_id: str
    data_path: str
    sequence: str
    options: dict
    settings: ServiceSettings


@dataclass
class _JobProcess:
    """A job process and its pipes: ``calls`` takes its one :class:`JobCall`, ``results`` brings progress and
    the outcome back."""

    process: Any
    calls: Any
    results: Any
    cancel: Any

    @classmethod
    def start(cls, warm: ServiceSettings | None) -> "_JobProcess":
        """Start a job process; a standby, given the server's settings as ``warm``, warms itself up (for a job
        with default options) before it reads its call."""
        ctx = context()
        results, results_end = ctx.Pipe(duplex=False)
        calls_end, calls = ctx.Pipe(duplex=False)
        cancel = ctx.Event()
        process = ctx.Process(target=_child, args=(results_end, calls_end, cancel, warm),
                              name="egomotion-job-standby" if warm is not None else "egomotion-job", daemon=True)
        process.start()
        results_end.close()  # only the child writes: its end closing is how a crash is seen
        calls_end.close()
        return cls(process, calls, results, cancel)

    def discard(self) -> None:
        """End a process that has no job (closing its call pipe ends it; killed if it is still warming up)."""
        self.calls.close()
        self.results.close()
        self.process.join(1)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(5)


@dataclass
class _Standbys:
    """Job processes started ahead, oldest first (thread-safe: every executor slot takes from here)."""

    waiting: list[_JobProcess] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    closed: bool = False  # the executor stopped: no more standbys

    def take(self) -> _JobProcess | None:
        with self.lock:
            while self.waiting:
                job_process = self.waiting.pop(0)
                if job_process.process.is_alive():
                    return job_process
                job_process.discard()  # died while waiting (killed by hand, out of memory): not for a job
        return None

    def put(self, job_process: _JobProcess, max_waiting: int) -> None:
        with self.lock:
            if not self.closed and len(self.waiting) < max_waiting:
                self.waiting.append(job_process)
                return
        job_process.discard()

    def wanted(self, max_waiting: int) -> bool:
        with self.lock:
            return not self.closed and len(self.waiting) < max_waiting

    def open(self) -> None:
        with self.lock:
            self.closed = False

    def close(self) -> list[_JobProcess]:
        """Take no more standbys; returns those waiting."""
        with self.lock:
            waiting, self.waiting, self.closed = self.waiting, [], True
        return waiting


_standbys = _Standbys()


def run_in_process(call: JobCall, progress: ProgressFn, should_cancel: Callable[[], bool],
                   on_start: Callable[[int], None] | None = None) -> dict:
    """Run one attempt in a process of its own (a standby if one is waiting); returns its ``results`` record.

    Raises ``egomotion.odometry.Cancelled``, :class:`JobAttemptError` (the job's own failure),
    :class:`JobProcessDied` or :class:`JobTimedOut`."""
    from egomotion.odometry import Cancelled

    job_process = _standbys.take() or _JobProcess.start(warm=None)
    process, receiver, cancel = job_process.process, job_process.results, job_process.cancel
    try:
        job_process.calls.send(call)
    except OSError:  # it died between the check and the call: its results pipe says so below
        pass
    job_process.calls.close()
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
        # the next job's process warms up now, while this slot is idle, not during this job
        if _standbys.wanted(call.settings.concurrency):
            _standbys.put(_JobProcess.start(warm=call.settings), call.settings.concurrency)


def _child(sender, calls, cancel, warm: ServiceSettings | None) -> None:
    """In the job's process: warm up if asked, wait for the attempt's call, run it, sending progress and then
    one outcome."""
    # The API process decides when a job stops (cancel, shutdown): a terminal's Ctrl-C is not for this process.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if warm is not None:
        from .job_preload import warm_process

        warm_process(warm)
    try:
        call: JobCall = calls.recv()
    except (EOFError, OSError):  # no job came: the executor stopped or the API process is gone
        return
    calls.close()
    from egomotion.logs import configure_logging, log_context
    from egomotion.odometry import Cancelled
    from egomotion.protocol.jobs import JobOptions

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
