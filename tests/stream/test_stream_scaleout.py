"""Two worker processes share four vehicles; killing one moves its vehicles to the other, with the gap reported."""
from __future__ import annotations

import time
from collections import Counter

import pytest

from clients.stream import VehicleClient, list_workers
from egomotion.data.kitti import open_kitti_sequence
from egomotion.images import resize
from egomotion.settings.streaming import StreamSettings
from egomotion.transport import open_session, start_router
from stream_support import WorkerProcess, free_endpoint, wait_until
from worker.sharding import assignment, owner

SIZE = (448, 128)
WORKERS = ("w-alpha", "w-beta")


def pick_vehicles() -> list[str]:
    """Four vehicle ids, two owned by each worker (the assignment is a pure function of the ids)."""
    chosen: dict[str, list[str]] = {w: [] for w in WORKERS}
    for i in range(100):
        vehicle = f"car-{i}"
        mine = chosen[owner(vehicle, WORKERS)]
        if len(mine) < 2:
            mine.append(vehicle)
    return sorted(v for vs in chosen.values() for v in vs)


def serving(session) -> dict[str, list[str]]:
    return {s["worker_id"]: sorted(s["owned_vehicles"]) for s in list_workers(session, timeout=2.0)}


def test_two_workers_four_vehicles_exactly_once_and_failover(sample_root):
    endpoint = free_endpoint()
    sequence = open_kitti_sequence(sample_root, "06").truncated(6)
    frames = [(resize(f.left, *SIZE), resize(f.right, *SIZE)) for f in (sequence.frame(i) for i in range(6))]
    camera = sequence.camera.scaled(*SIZE)
    vehicles = pick_vehicles()
    expected = assignment(vehicles, WORKERS)
    answers: Counter = Counter()

    with start_router(endpoint):
        processes = {w: WorkerProcess(endpoint, w) for w in WORKERS}
        settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=60)
        session = open_session(settings)
        clients = {v: VehicleClient(v, camera, settings, session=session,
                                    callback=lambda r: answers.update([(r.vehicle_id, r.seq)])) for v in vehicles}
        try:
            want = {w: sorted(v for v in vehicles if expected[v] == w) for w in WORKERS}
            wait_until(lambda: serving(session) == want, 90, f"both workers up and serving {want}", interval=0.5)
            for client in clients.values():
                client.wait_for_worker(10)

            def round_of(index: int) -> dict[str, object]:
                seqs = {v: c.send(*frames[index]) for v, c in clients.items()}
                return {v: clients[v].result(seqs[v], timeout=60) for v in vehicles}

            for index in range(3):
                results = round_of(index)
                for vehicle, result in results.items():
                    assert result.header.worker_id == expected[vehicle]
                    assert result.status == ("no_estimate" if index == 0 else "ok"), result.header
            processes["w-alpha"].kill()  # a crash: no goodbye
            survivors = {"w-beta": vehicles}
            wait_until(lambda: serving(session) == survivors, 15, "w-beta to take over every vehicle", interval=0.2)
            moved = [v for v in vehicles if expected[v] == "w-alpha"]
            for index in range(3, 5):
                results = round_of(index)
                for vehicle, result in results.items():
                    assert result.header.worker_id == "w-beta" and result.seq == index
                    if vehicle in moved and index == 3:  # the new owner has no previous frame: it says so
                        assert result.reset and result.status == "no_estimate"
                        assert result.header.reset_reason.startswith("new owner")
                        assert "w-alpha left" in result.header.reset_reason
                    else:
                        assert not result.reset and result.status == "ok"
                        assert result.header.prev_seq == index - 1
            wait_until(lambda: len(answers) == 5 * len(vehicles), 5, "every answer")
            time.sleep(0.5)  # a duplicate, if any, would arrive by now
            assert set(answers) == {(v, s) for v in vehicles for s in range(5)}
            assert set(answers.values()) == {1}, "every frame answered exactly once"
        finally:
            for client in clients.values():
                client.close()
            session.close()
            for process in processes.values():
                process.stop()
    assert all(p.proc.returncode is not None for p in processes.values())


@pytest.mark.parametrize("vehicles", [[f"v{i}" for i in range(20)]])
def test_assignment_of_the_pick_is_balanced(vehicles):
    owners = Counter(assignment(vehicles, WORKERS).values())
    assert set(owners) == set(WORKERS) and min(owners.values()) >= 5
