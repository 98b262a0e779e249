"""The secure streaming deployment: a real router with the config `egomotion secure-zenoh` writes
(TLS only, client certificates required, the fleet's ACL), a real worker and vehicles with their certificates, and
each attack refused, a second worker certificate answering as the owning worker included. Plus the SDK's own check,
on a plain router: a result is accepted only from the worker that owns its vehicle, in that worker's key space.
"""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from clients.stream import VehicleClient, list_workers
from egomotion.cli import main as cli
from egomotion.data.kitti import open_kitti_sequence
from egomotion.images import resize
from egomotion.protocol import ResultHeader, encode_result, keys, pose_list
from egomotion.protocol.sharding import owner
from egomotion.security.acl import fleet_acl
from egomotion.security.identity import WorkerIdentityError, checked_worker_id, may_use, worker_id_for
from egomotion.settings.streaming import RouterSettings, StreamSettings, WorkerSettings
from egomotion.transport import TransportError, open_session, start_router
from stream_support import forge_frame, free_endpoint, wait_until
from worker.worker import Worker

SIZE = (448, 128)
WORKER = "w-secure.worker"  # an instance of the worker certificate "worker"
FAKE_WORKER = next(f"w{i}" for i in range(1000) if owner("car-1", [WORKER, f"w{i}"]) == f"w{i}")  # would win car-1
# an id of certificate "worker" that would win car-1: only that certificate may declare it
FAKE_OF_WORKER_CERT = next(f"w{i}.worker" for i in range(1000) if owner("car-1", [WORKER, f"w{i}.worker"]) != WORKER)


def forged_result(vehicle: str, seq: int, worker_id: str) -> bytes:
    """A made-up answer: 500 m forward."""
    pose = np.eye(4)
    pose[2, 3] = 500.0
    return encode_result(ResultHeader(vehicle_id=vehicle, seq=seq, prev_seq=seq - 1, status="ok", pose=pose_list(pose),
                                      accumulated_pose=pose_list(pose), origin_seq=0, worker_id=worker_id))


@pytest.fixture(scope="module")
def frames(sample_root):
    sequence = open_kitti_sequence(sample_root, "06").truncated(6)
    return sequence.camera.scaled(*SIZE), [(resize(f.left, *SIZE), resize(f.right, *SIZE))
                                           for f in (sequence.frame(i) for i in range(6))]


class Received:
    """A raw zenoh subscriber that records what reaches it."""

    def __init__(self, session, key: str) -> None:
        self.keys: list[str] = []
        self._sub = session.declare_subscriber(key, lambda s: self.keys.append(str(s.key_expr)))


def test_the_sdk_accepts_a_result_only_from_the_worker_that_owns_the_vehicle(frames):
    """No ACL here (a plain loopback router): the SDK's own check refuses a made-up worker's answer."""
    camera, images = frames
    endpoint = free_endpoint()
    settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=60)
    with start_router(endpoint), Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id=WORKER, hypotheses=30,
                                                       linear_only=True)):
        with VehicleClient("car-1", camera, settings) as client, open_session(settings) as rogue:
            client.wait_for_worker(10)
            assert client.request(*images[0]).reset
            rogue.put(keys.motion_key(FAKE_WORKER, "car-1"), forged_result("car-1", 1, FAKE_WORKER))  # no token
            rogue.put(keys.motion_key(WORKER, "car-1"), forged_result("car-2", 1, WORKER))  # another vehicle's
            rogue.put(keys.motion_key(FAKE_WORKER, "car-1"), forged_result("car-1", 1, WORKER))  # another's key space
            wait_until(lambda: client.results.rejected_results == 3, 5, "the three forged results to be refused")
            answer = client.request(*images[1])
            assert answer.header.worker_id == WORKER and abs(answer.pose[2, 3]) < 5.0
            assert client.results.drain() == []  # nothing forged was delivered


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    """`egomotion secure-zenoh` for two vehicles and two worker names, a router on its config."""
    folder = tmp_path_factory.mktemp("secure")
    assert cli(["secure-zenoh", "--out", str(folder), "--vehicles", "car-1,car-2", "--workers", "worker,worker-b",
                "--rest-port", ""]) == 0
    port = free_endpoint().rsplit(":", 1)[1]
    router = start_router(f"tls/127.0.0.1:{port}", RouterSettings(zenoh_config_file=folder / "router.json5"))
    try:
        yield folder, f"tls/localhost:{port}", router
    finally:
        router.close()


def client_settings(folder: Path, endpoint: str, name: str, cls=StreamSettings, **extra):
    return cls(zenoh_config_file=folder / "clients" / f"{name}.json5", zenoh_connect=[endpoint], **extra)


def test_the_secure_config_is_tls_only_with_client_certificates_and_a_default_deny_acl(secure):
    folder, endpoint, _ = secure
    config = json.loads("".join(l for l in (folder / "router.json5").read_text().splitlines(True)
                                if not l.startswith("//")))
    assert config["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert config["transport"]["link"]["tls"]["enable_mtls"] is True
    assert config["access_control"]["enabled"] and config["access_control"]["default_permission"] == "deny"
    for path in (folder / "tls").glob("*-key.pem"):
        assert path.stat().st_mode & 0o077 == 0, f"{path} is readable by others"
    # no certificate, no session
    with pytest.raises(TransportError):
        open_session(StreamSettings(zenoh_connect=[endpoint]))


def test_each_attack_is_refused_by_the_secure_router(secure, frames):
    folder, endpoint, router = secure
    camera, images = frames
    worker = Worker(client_settings(folder, endpoint, "worker", WorkerSettings, worker_id=WORKER, hypotheses=30,
                                    linear_only=True)).start()
    car1 = VehicleClient("car-1", camera, client_settings(folder, endpoint, "car-1", result_timeout_s=60))
    car2 = VehicleClient("car-2", camera, client_settings(folder, endpoint, "car-2", result_timeout_s=60))
    rogue = open_session(client_settings(folder, endpoint, "worker-b"))  # a second worker certificate, misused
    thief = open_session(client_settings(folder, endpoint, "car-2"))  # car-2's certificate, a session of its own
    try:
        car1.wait_for_worker(10)
        car2.wait_for_worker(10)
        # (a session also delivers its own puts to its own subscribers: the thief publishes nothing)
        stolen_results = Received(thief, keys.ALL_MOTION)
        stolen_frames = Received(thief, keys.frames_key("car-1"))
        stolen_one = Received(thief, keys.vehicle_results("car-1", "motion"))
        assert car1.request(*images[0]).reset
        assert car2.request(*images[0]).reset  # each vehicle is served through TLS and the ACL

        # another worker certificate answering as the owner: in the owner's key space the router drops it; in its
        # own key space (the only one it may publish in) the SDK refuses it, and a made-up worker of its own too.
        # A vehicle's certificate on another vehicle's results: the router drops it (car-1's SDK never sees it)
        rogue.put(keys.motion_key(WORKER, "car-1"), forged_result("car-1", 1, WORKER))
        rogue.put(keys.motion_key("worker-b", "car-1"), forged_result("car-1", 1, WORKER))
        rogue.put(keys.motion_key("x.worker-b", "car-1"), forged_result("car-1", 1, "x.worker-b"))
        car2.session.put(keys.motion_key(WORKER, "car-1"), forged_result("car-1", 1, WORKER))
        wait_until(lambda: car1.results.rejected_results >= 2, 5, "the second certificate's results to be refused")
        time.sleep(0.5)
        assert car1.results.rejected_results == 2
        answer = car1.request(*images[1])
        assert answer.header.worker_id == WORKER and abs(answer.pose[2, 3]) < 5.0 and not answer.reset
        assert car1.results.drain() == []

        # a vehicle declaring a worker token, or the second certificate one of the first's worker ids (each would take
        # car-1 over): refused, nobody sees them
        token = car2.session.liveliness().declare_token(keys.worker_token_key(FAKE_WORKER))
        stolen_id = rogue.liveliness().declare_token(keys.worker_token_key(FAKE_OF_WORKER_CERT))
        time.sleep(1.0)
        assert worker.status()["live_workers"] == [WORKER] and "car-1" in worker.status()["owned_vehicles"]
        assert car1.results.workers.live == {WORKER}
        assert car1.request(*images[2]).header.worker_id == WORKER

        # replaying a sequence number on another vehicle's key to reset it: dropped by the router
        car2.session.put(keys.frames_key("car-1"), forge_frame("car-1", 0, *images[0], camera))
        time.sleep(0.5)
        after = car1.request(*images[3])
        assert after.status == "ok" and not after.reset and after.header.prev_seq == 2

        # reading another vehicle's results or frames: nothing arrives (not even car-2's own: `*` is not its key)
        assert stolen_results.keys == [] and stolen_one.keys == []
        assert stolen_frames.keys == []
        # the workers' status (which vehicles exist) is not for vehicles
        assert list_workers(thief, timeout=1.0) == []

        # the router's admin space: no client reads it, not even a worker
        router_zid = str(router.session.info.zid())
        local = [str(r.ok.key_expr) for r in router.session.get(f"@/{router_zid}/**", timeout=1.0) if r.ok]
        assert local, "the admin space is on (the REST health check reads it locally): the refusal below is the ACL's"
        for session in (thief, rogue):
            replies = [str(r.ok.key_expr) for r in session.get("@/**", timeout=1.0) if r.ok is not None]
            assert not [k for k in replies if k.startswith(f"@/{router_zid}")], replies
        token.undeclare()
        stolen_id.undeclare()
    finally:
        for closing in (car1, car2):
            closing.close()
        rogue.close()
        thief.close()
        worker.stop()


def test_egomotion_stream_as_a_vehicle_through_the_secure_router(secure, sample_root, tmp_path):
    """The documented vehicle command: `egomotion stream --zenoh-config clients/car-1.json5 --connect tls/...`."""
    import os
    import subprocess
    import sys

    from stream_support import REPO

    folder, endpoint, _ = secure
    settings = client_settings(folder, endpoint, "worker", WorkerSettings, worker_id=WORKER, hypotheses=30,
                               linear_only=True)
    with Worker(settings):
        proc = subprocess.run(
            [sys.executable, "-m", "egomotion", "stream", "--zenoh-config", str(folder / "clients" / "car-1.json5"),
             "--connect", endpoint, "--vehicle", "car-1", "--data", str(sample_root), "--sequence", "06",
             "--out", str(tmp_path / "out"), "--max-frames", "3", "--send-size", "448x128", "--quiet"],
            cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = (tmp_path / "out" / "stream.csv").read_text().splitlines()[1:]
    assert [row.split(",")[2] for row in rows] == ["no_estimate", "ok", "ok"], rows
    assert all(WORKER in row for row in rows)


def test_secure_zenoh_names_what_is_wrong(tmp_path, capsys):
    for argv, needle in [(["--vehicles", "car/1"], "car/1"), (["--vehicles", "car 1"], "invalid"),
                         (["--vehicles", "router"], "router"), (["--vehicles", "car-1", "--workers", "car-1"], "both"),
                         (["--vehicles", "car-1", "--listen", "tcp/0.0.0.0:7447"], "tls/ endpoints only")]:
        assert cli(["secure-zenoh", "--out", str(tmp_path / "s"), *argv]) == 2, argv
        assert needle in capsys.readouterr().err, argv


def test_a_worker_serves_only_under_an_id_of_its_certificate(secure):
    folder, endpoint, _ = secure
    settings = client_settings(folder, endpoint, "worker-b", WorkerSettings, worker_id=WORKER, hypotheses=30,
                               linear_only=True)
    with pytest.raises(WorkerIdentityError, match="worker-b"):
        Worker(settings)
    derived = Worker(client_settings(folder, endpoint, "worker-b", WorkerSettings, hypotheses=30, linear_only=True))
    assert derived.worker_id.endswith(".worker-b")


def test_the_generated_acl_gives_each_worker_certificate_its_own_key_space(secure):
    folder, _, _ = secure
    config = json.loads("".join(l for l in (folder / "router.json5").read_text().splitlines(True)
                                if not l.startswith("//")))
    acl = config["access_control"]
    rules = {rule["id"]: rule for rule in acl["rules"]}
    for name in ("worker", "worker-b"):
        (policy,) = [p for p in acl["policies"] if p["subjects"] == [f"worker-{name}"]]
        publishing = [rules[r] for r in policy["rules"] if "put" in rules[r]["messages"]
                      and rules[r]["flows"] == ["ingress"]]
        assert [r["key_exprs"] for r in publishing] == [[f"egomotion/v1/workers/{name}/**",
                                                         f"egomotion/v1/workers/$*.{name}/**"]]
    with pytest.raises(ValueError, match="b.worker"):  # one certificate's instance ids must not hold another's
        fleet_acl(["car-1"], ["worker", "b.worker"])


def test_the_worker_ids_of_a_certificate():
    assert may_use("worker", "worker") and may_use("h-1-ab.worker", "worker")
    assert not may_use("h-1-ab.worker-b", "worker") and not may_use("xworker", "worker") and not may_use("w", "worker")
    assert worker_id_for("worker", "h" * 80) == "h" * 57 + ".worker"  # 64 characters, the instance cut short
    assert worker_id_for("n" * 64, "h-1") == "n" * 64  # no room for an instance: the name alone
    assert checked_worker_id(None, None, "h-1-ab") == "h-1-ab" and checked_worker_id("w-9", None, "h") == "w-9"
    assert checked_worker_id(None, "worker", "h-1-ab") == "h-1-ab.worker"
    with pytest.raises(WorkerIdentityError, match="'w-9' is not one of certificate 'worker'"):
        checked_worker_id("w-9", "worker", "h-1-ab")
