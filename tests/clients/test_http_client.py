"""The HTTP SDK (``clients.http``): it needs no server package, and its two clients follow a job by one rule."""
from __future__ import annotations

import asyncio
import subprocess
import sys

import pytest

from clients.http import ApiError, AsyncEgomotionClient, EgomotionClient, JobFailed
from service_harness import FAST, REPO, USER_KEY, ServiceProcess


def test_the_sdk_imports_no_server_package() -> None:
    """Before: ``clients.http`` imported its models from ``service.models``."""
    code = "import sys, clients.http; print(sorted(m for m in sys.modules if m.split('.')[0] in ('service', 'worker')))"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with ServiceProcess(tmp_path_factory.mktemp("sdk")) as service:
        yield service


def _both_wait(server: ServiceProcess, job_id: str, **kwargs):
    """``wait`` of the sync and of the async client on one job: each one's answer, or the exception it raised."""
    def sync():
        with EgomotionClient(server.url, USER_KEY) as client:
            try:
                return client.wait(job_id, **kwargs)
            except Exception as exc:  # noqa: BLE001 - compared below
                return exc

    async def in_async():
        async with AsyncEgomotionClient(server.url, USER_KEY) as client:
            try:
                return await client.wait(job_id, **kwargs)
            except Exception as exc:  # noqa: BLE001 - compared below
                return exc

    return sync(), asyncio.run(in_async())


def test_both_clients_wait_alike(server) -> None:
    """The same answers from both clients: the finished job, a 404 at once, JobFailed for a cancelled job (or the
    job itself with raise_on_failure=False), TimeoutError for one still running."""
    with EgomotionClient(server.url, USER_KEY) as client:
        done = client.submit_path("kitti", "06", {**FAST, "max_frames": 4})
        for answer in _both_wait(server, done.id, timeout=120):
            assert not isinstance(answer, Exception) and answer.state == "succeeded", answer
        for answer in _both_wait(server, "0" * 32, timeout=30):  # a 4xx ends the wait at once
            assert isinstance(answer, ApiError) and answer.status == 404, answer

        long = client.submit_path("kitti", "06", FAST)  # 50 pairs: seconds, far past the wait below
        for answer in _both_wait(server, long.id, timeout=0.3):
            assert isinstance(answer, TimeoutError) and long.id in str(answer), answer
        client.cancel(long.id)
        for answer in _both_wait(server, long.id, timeout=120):
            assert isinstance(answer, JobFailed) and answer.job.state == "cancelled", answer
        for answer in _both_wait(server, long.id, timeout=120, raise_on_failure=False):
            assert not isinstance(answer, Exception) and answer.state == "cancelled", answer
