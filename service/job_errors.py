"""How a job attempt ends badly, and what its record's ``error`` then says: the exceptions of a job's process
(``service.job_process``) and the rule telling bad input from a fault of the service (``service.executor``)."""
from __future__ import annotations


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


_USER_ERRORS = (ValueError, FileNotFoundError, NotADirectoryError)  # DatasetError, ImageError, PoseFileError


def is_user_error(exc: BaseException) -> bool:
    """Bad input (named in the message), as opposed to a fault of the service (logged with its traceback)."""
    return isinstance(exc, (*_USER_ERRORS, JobAttemptError, JobProcessDied, JobTimedOut))


def describe_error(exc: BaseException) -> str:
    """The job record's ``error``: the message for bad input, type and message for anything else."""
    if is_user_error(exc):
        return str(exc) or type(exc).__name__
    return f"{type(exc).__name__}: {exc}"
