"""Liveness follows the processing loop: a worker whose loop is wedged in the estimator withdraws
its token, says so in its status and to the container health check, and stops (``run_worker`` returns 3); inside
``egomotion serve`` the supervisor starts a new worker, and the vehicle is served again."""
from __future__ import annotations

import importlib.util
import threading

import pytest

from clients.stream import VehicleClient, list_workers
from egomotion.data.kitti import open_kitti_sequence
from egomotion.images import resize
from egomotion.protocol import keys
from egomotion.settings.streaming import StreamSettings, WorkerSettings
from egomotion.transport import open_session, start_router
from stream_support import REPO, free_endpoint, wait_until
from worker.supervisor import WorkerSupervisor
from worker.worker import STALLED, estimator_from_settings, run_worker

SIZE = (448, 128)


class Wedged:
    """A real Estimator whose ``measure`` blocks until released: a processing loop stuck inside the estimator
    (the fault cannot be produced on demand otherwise)."""

    def __init__(self, settings: WorkerSettings) -> None:
        self._estimator = estimator_from_settings(settings)
        self.entered = threading.Event()
        self.release = threading.Event()

    def __getattr__(self, name: str):
        return getattr(self._estimator, name)

    def measure(self, *args, **kwargs):
        self.thread = threading.current_thread()
        self.entered.set()
        self.release.wait(60)
        return self._estimator.measure(*args, **kwargs)

    def unwedge(self) -> None:
        """Let the abandoned thread go on and end (a thread still inside OpenCV at exit aborts the interpreter)."""
        self.release.set()
        if getattr(self, "thread", None) is not None:
            self.thread.join(30)


@pytest.fixture(scope="module")
def frames(sample_root):
    sequence = open_kitti_sequence(sample_root, "06").truncated(3)
    return sequence.camera.scaled(*SIZE), [(resize(f.left, *SIZE), resize(f.right, *SIZE))
                                           for f in (sequence.frame(i) for i in range(3))]


def healthcheck_module():
    spec = importlib.util.spec_from_file_location("egomotion_healthcheck", REPO / "docker" / "healthcheck.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def live_workers(endpoint: str) -> list[str]:
    """The worker tokens a new session sees (a session with a liveliness subscriber of its own may answer a
    liveliness query from what it has received so far)."""
    with open_session(StreamSettings(zenoh_connect=[endpoint])) as session:
        return sorted(keys.worker_of(str(r.ok.key_expr))
                      for r in session.liveliness().get(keys.WORKER_TOKENS, timeout=2) if r.ok is not None)


def test_a_wedged_processing_loop_withdraws_the_token_fails_the_health_check_and_stops(frames, monkeypatch):
    camera, images = frames
    endpoint = free_endpoint()
    settings = WorkerSettings(zenoh_connect=[endpoint], worker_id="w-wedged", heartbeat_timeout_s=2.0,
                              hypotheses=30, linear_only=True)
    wedged = Wedged(settings)
    monkeypatch.setenv("EGOMOTION_ZENOH_CONNECT", endpoint)
    monkeypatch.setenv("EGOMOTION_WORKER_ID", "w-wedged")
    check = healthcheck_module().check_worker
    stop, ready, code = threading.Event(), threading.Event(), []
    with start_router(endpoint), VehicleClient("car-wedge", camera, StreamSettings(zenoh_connect=[endpoint])) as client:
        thread = threading.Thread(target=lambda: code.append(run_worker(settings, stop, wedged, lambda w: ready.set())))
        thread.start()
        try:
            assert ready.wait(30)
            client.wait_for_worker(10)
            assert client.request(*images[0], timeout=30).reset
            assert check() is None  # healthy while the loop comes round
            assert list_workers(client.session)[0]["healthy"] is True
            client.send(*images[1])
            assert wedged.entered.wait(30)  # the loop is stuck in the estimator from now on
            wait_until(lambda: "w-wedged" not in live_workers(endpoint), 10, "the wedged worker's token to go")
            problem = check()
            assert problem is not None and "no live worker token w-wedged" in problem, problem
            thread.join(10)
            assert code == [STALLED]
        finally:
            stop.set()
            wedged.unwedge()
            thread.join(15)


@pytest.mark.parametrize("shared", [False, True], ids=["own-session", "router-session"])
def test_the_supervisor_of_egomotion_serve_starts_a_new_worker_after_a_stall(frames, shared):
    """``shared``: the workers run in the router's own session, as in ``egomotion serve``."""
    camera, images = frames
    endpoint = free_endpoint()
    settings = WorkerSettings(zenoh_connect=[endpoint], heartbeat_timeout_s=2.0, hypotheses=30, linear_only=True)
    wedged = Wedged(settings)
    estimators = iter([wedged, estimator_from_settings(settings)])
    stop = threading.Event()
    with start_router(endpoint) as router, \
            VehicleClient("car-super", camera, StreamSettings(zenoh_connect=[endpoint])) as client:
        supervisor = WorkerSupervisor(settings, stop, session=router.session if shared else None,
                                      estimator_factory=lambda: next(estimators), backoff_s=0.2).start()
        try:
            wait_until(lambda: supervisor.check()[0], 30, "the first worker serving")
            first = supervisor.current.worker_id
            client.wait_for_worker(10)
            assert client.request(*images[0], timeout=30).reset
            client.send(*images[1])
            assert wedged.entered.wait(30)
            wait_until(lambda: not supervisor.check()[0], 10, "the supervisor to see the stall")
            assert "stalled" in supervisor.check()[1] or "no stream worker" in supervisor.check()[1]
            wait_until(lambda: supervisor.check()[0] and supervisor.current.worker_id != first, 30, "a new worker")
            assert supervisor.restarts == 1 and "stalled" in supervisor.last_failure
            assert "1 restart(s)" in supervisor.check()[1]
            wait_until(lambda: live_workers(endpoint) == [supervisor.current.worker_id], 10, "only the new token")
            client.wait_for_worker(10)
            served = client.request(*images[2], timeout=30)
            assert served.header.worker_id == supervisor.current.worker_id and served.reset
        finally:
            stop.set()
            wedged.unwedge()
            supervisor.join(15)
