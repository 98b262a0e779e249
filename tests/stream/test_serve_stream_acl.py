"""`egomotion serve` on loopback: its worker runs in the router's own session and every client is
a vehicle, so a client's fake worker token, forged result or admin-space query is refused there too."""
from __future__ import annotations

import importlib.util
import time
from pathlib import Path

from clients.stream import VehicleClient
from egomotion.data.kitti import open_kitti_sequence
from egomotion.images import resize
from egomotion.protocol import keys
from egomotion.protocol.sharding import owner
from egomotion.settings.streaming import StreamSettings
from egomotion.transport import open_session
from service_harness import REPO, ServiceProcess, free_port
from test_stream_security import forged_result

SIZE = (448, 128)


def test_serve_refuses_fake_workers_forged_results_and_admin_queries_from_its_clients(tmp_path: Path, sample_root,
                                                                                      monkeypatch) -> None:
    sequence = open_kitti_sequence(sample_root, "06").truncated(4)
    camera = sequence.camera.scaled(*SIZE)
    images = [(resize(f.left, *SIZE), resize(f.right, *SIZE)) for f in (sequence.frame(i) for i in range(4))]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    service = ServiceProcess(tmp_path / "state", command=["-m", "egomotion", "serve", "--zenoh-listen", endpoint])
    service.start()
    settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=60)
    try:
        with VehicleClient("car-1", camera, settings) as vehicle, open_session(settings) as attacker:
            vehicle.wait_for_worker(30)
            assert vehicle.request(*images[0]).reset
            (embedded,) = vehicle.results.workers.live
            fake = next(f"w{i}" for i in range(1000) if owner("car-1", [embedded, f"w{i}"]) == f"w{i}")

            token = attacker.liveliness().declare_token(keys.worker_token_key(fake))  # would take car-1 over
            # in the real worker's name and key space
            attacker.put(keys.motion_key(embedded, "car-1"), forged_result("car-1", 1, embedded))
            time.sleep(1.0)
            assert vehicle.results.workers.live == {embedded}
            assert vehicle.results.drain() == [] and vehicle.results.rejected_results == 0  # never reached it
            answer = vehicle.request(*images[1])
            assert answer.header.worker_id == embedded and abs(answer.pose[2, 3]) < 5.0 and not answer.reset

            mine = str(attacker.info.zid())
            admin = [str(r.ok.key_expr) for r in attacker.get("@/**", timeout=1.0) if r.ok is not None]
            assert all(key.startswith(f"@/{mine}") for key in admin), admin  # only its own session's
            token.undeclare()

            # the container health check of the all-in-one image still sees the worker (status queries allowed)
            spec = importlib.util.spec_from_file_location("egomotion_healthcheck", REPO / "docker" / "healthcheck.py")
            healthcheck = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(healthcheck)
            monkeypatch.setenv("EGOMOTION_ZENOH_CONNECT", endpoint)
            assert healthcheck.check_worker() is None
    finally:
        service.stop()
