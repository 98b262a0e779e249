"""A secure deployment of two linked routers (`egomotion secure-zenoh --router ... --router ...`): real routers on
loopback, linked over mutual TLS by their own certificates, a worker on one, vehicles on the other; the vehicle is
served across the link, the per-vehicle ACL still holds across it, and a vehicle's certificate cannot link as a
router.
"""
from __future__ import annotations

import json
import time

import pytest

from clients.stream import VehicleClient
from egomotion.cli import main as cli
from egomotion.data.kitti import open_kitti_sequence
from egomotion.images import resize
from egomotion.protocol import keys
from egomotion.settings.streaming import RouterSettings, StreamSettings, WorkerSettings
from egomotion.transport import open_session, start_router
from stream_support import free_endpoint, wait_until
from worker.worker import Worker

SIZE = (448, 128)
WORKER = "w-linked.worker"  # an instance of the worker certificate


def _port() -> int:
    return int(free_endpoint().rsplit(":", 1)[1])


def _json5(path) -> dict:
    return json.loads("".join(line for line in path.read_text().splitlines(True) if not line.startswith("//")))


@pytest.fixture(scope="module")
def linked(tmp_path_factory):
    """Routers ``site-a`` and ``site-b`` from the command's files; b connects to a, as the files say."""
    folder = tmp_path_factory.mktemp("linked")
    port_a, port_b = _port(), _port()
    assert cli(["secure-zenoh", "--out", str(folder), "--vehicles", "car-1,car-2", "--rest-port", "",
                "--router", f"site-a=localhost:{port_a},127.0.0.1", "--router", f"site-b=localhost:{port_b}"]) == 0
    routers = []
    try:
        for name, port in (("site-a", port_a), ("site-b", port_b)):
            settings = RouterSettings(zenoh_config_file=folder / "routers" / f"{name}.json5")
            routers.append(start_router(f"tls/127.0.0.1:{port}", settings))
        yield folder, f"tls/localhost:{port_a}", f"tls/localhost:{port_b}"
    finally:
        for router in routers:
            router.close()


def _settings(folder, endpoint: str, name: str, cls=StreamSettings, **extra):
    return cls(zenoh_config_file=folder / "clients" / f"{name}.json5", zenoh_connect=[endpoint], **extra)


def test_linked_router_files_connect_by_certificate_and_name_each_other_in_the_acl(linked):
    folder, endpoint_a, _ = linked
    a, b = (_json5(folder / "routers" / f"site-{x}.json5") for x in "ab")
    assert a["connect"]["endpoints"] == [] and b["connect"]["endpoints"] == [endpoint_a]
    tls_b = b["transport"]["link"]["tls"]
    assert tls_b["connect_certificate"].endswith("site-b.pem") and tls_b["verify_name_on_connect"] is True
    subjects = {s["id"]: s for s in b["access_control"]["subjects"]}
    assert subjects["routers"]["cert_common_names"] == ["site-a", "site-b"]
    assert not (folder / "router.json5").exists()


def test_a_vehicle_on_one_router_is_served_by_a_worker_on_the_other_and_the_acl_holds(linked, sample_root):
    folder, endpoint_a, endpoint_b = linked
    sequence = open_kitti_sequence(sample_root, "06").truncated(3)
    camera = sequence.camera.scaled(*SIZE)
    images = [(resize(f.left, *SIZE), resize(f.right, *SIZE)) for f in (sequence.frame(i) for i in range(3))]
    worker = Worker(_settings(folder, endpoint_b, "worker", WorkerSettings, worker_id=WORKER, hypotheses=30,
                              linear_only=True)).start()
    car1 = VehicleClient("car-1", camera, _settings(folder, endpoint_a, "car-1", result_timeout_s=60))
    thief = open_session(_settings(folder, endpoint_b, "car-2"))  # another vehicle, on the worker's router
    # car-2's certificate in router mode: a link of its own to site-a, as if it were a router of the deployment
    impostor = open_session(_settings(folder, endpoint_a, "car-2", zenoh_mode="router"))
    try:
        stolen = []
        thief.declare_subscriber(keys.ALL_MOTION, lambda sample: stolen.append(str(sample.key_expr)))
        car1.wait_for_worker(15)
        assert car1.request(*images[0]).reset
        answer = car1.request(*images[1])
        assert answer.status == "ok" and answer.header.worker_id == WORKER, answer

        # the impostor declares a worker token (one that could take car-1 over): site-a applies car-2's rules
        token = impostor.liveliness().declare_token(keys.worker_token_key("w-impostor"))
        time.sleep(1.0)
        assert car1.results.workers.live == {WORKER}
        assert car1.request(*images[2]).header.worker_id == WORKER
        token.undeclare()
        wait_until(lambda: worker.status()["live_workers"] == [WORKER], 5, "the worker to see only itself")
        assert stolen == []  # car-1's results crossed the link to its own subscriber, not to car-2's
    finally:
        car1.close()
        thief.close()
        impostor.close()
        worker.stop()


def test_secure_zenoh_names_what_is_wrong_with_a_router(tmp_path, capsys):
    for routers, needle in [(["site-a"], "NAME=HOST"), (["site-a=h1,h2:7000"], "only the first host"),
                            (["site-a=h1", "site-a=h2"], "twice"), (["car-1=h1", "site-b=h2"], "a vehicle and a router"),
                            (["site/a=h1", "site-b=h2"], "site/a")]:
        argv = ["secure-zenoh", "--out", str(tmp_path / "s"), "--vehicles", "car-1"]
        assert cli(argv + [arg for r in routers for arg in ("--router", r)]) == 2, routers
        assert needle in capsys.readouterr().err, routers
