"""Job processes started ahead: a job runs in a standby process that warmed up before it came,
each job still in a process of its own (never reused), and a standby that died while waiting is not given a job."""
from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from egomotion.settings.service import ServiceSettings
from service import job_process
from service.job_process import JobCall, close_standbys, run_in_process, standby_pids, warm_up
from service_harness import FAST, wait_for

SAMPLE = Path(__file__).resolve().parents[2] / "egomotion" / "sample"


@pytest.fixture()
def settings(tmp_path):
    settings = ServiceSettings(state_dir=tmp_path, data_root=SAMPLE, log_level="WARNING")
    warm_up(settings)
    yield settings
    close_standbys()


def _run(settings: ServiceSettings, job_id: str) -> tuple[int, dict]:
    """Run a three-frame job; returns the process it ran in and its results."""
    pids: list[int] = []
    results = run_in_process(JobCall(job_id, str(SAMPLE / "kitti"), "06", {**FAST, "max_frames": 3}, settings),
                             lambda *_: None, lambda: False, pids.append)
    return pids[0], results


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_each_job_runs_in_the_standby_started_ahead_and_a_new_one_waits_for_the_next(settings) -> None:
    first_standby, = wait_for(standby_pids, 30, what="a standby job process")
    pid, results = _run(settings, "job-a")
    assert pid == first_standby and results["frames"] == [0, 1], results
    wait_for(lambda: not _alive(pid), 30, what="the used process to end")
    second_standby, = standby_pids()
    assert second_standby != pid  # a process serves one job, never two
    assert _run(settings, "job-b")[0] == second_standby


def test_a_standby_that_died_while_waiting_is_not_given_the_job(settings) -> None:
    standby, = wait_for(standby_pids, 30, what="a standby job process")
    os.kill(standby, signal.SIGKILL)
    wait_for(lambda: not job_process._standbys.waiting[0].process.is_alive(), 30, what="the standby to die")
    pid, results = _run(settings, "job-c")
    assert pid != standby and results["frames"] == [0, 1], results


def test_stopping_ends_the_waiting_standbys(settings) -> None:
    standby, = wait_for(standby_pids, 30, what="a standby job process")
    close_standbys()
    assert standby_pids() == [] and not _alive(standby)
