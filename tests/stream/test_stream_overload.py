"""The overload policy with a real router and worker: a frame that waited too long is answered ``stale`` with how late
it was, no vehicle starves while others flood the worker, the motion prior restarts after a dropped frame, a vehicle
beyond ``max_vehicles`` has each frame answered ``refused``, and the worker's gauges show its backlog and drop rate."""
from __future__ import annotations

import re
import threading
import time
import urllib.request

import numpy as np
import pytest

from clients.stream import FramePublisher, VehicleClient
from egomotion.data.kitti import open_kitti_sequence
from egomotion.guide import UNGUIDED, PairGuide
from egomotion.images import resize
from egomotion.settings.streaming import StreamSettings, WorkerSettings
from egomotion.transport import open_session, start_router
from stream_support import free_endpoint, wait_until
from worker.worker import Worker, estimator_from_settings

SIZE = (448, 128)
FAST = dict(hypotheses=30, linear_only=True)


@pytest.fixture(scope="module")
def clip(sample_root):
    sequence = open_kitti_sequence(sample_root, "06").truncated(8)
    frames = [sequence.frame(i) for i in range(len(sequence))]
    return sequence.camera.scaled(*SIZE), [(resize(f.left, *SIZE), resize(f.right, *SIZE)) for f in frames]


def scrape(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
        return response.read().decode()


def gauge(text: str, name: str, worker: str) -> float:
    match = re.search(rf'^{name}\{{worker_id="{re.escape(worker)}"\}} (\S+)$', text, re.MULTILINE)
    assert match, f"{name} of {worker} not in the metrics"
    return float(match.group(1))


def test_a_frame_that_waited_too_long_is_answered_stale_with_how_late_and_counted_in_the_gauges(clip):
    camera, images = clip
    endpoint = free_endpoint()
    # queue policy: every frame is served in order, so only its wait can make it stale; frame 2 is sent before 1 and
    # held (reorder_wait_ms) until frame 1 comes 0.6 s later: by then it waited longer than max_age_ms
    settings = WorkerSettings(zenoh_connect=[endpoint], worker_id="w-stale", behind_policy="queue", max_age_ms=300,
                              reorder_wait_ms=5000, metrics_port=0, metrics_host="127.0.0.1", **FAST)
    with start_router(endpoint), Worker(settings) as worker:
        assert gauge(scrape(worker.metrics_port), "egomotion_worker_drop_ratio", "w-stale") == 0.0
        with VehicleClient("car-late", camera, StreamSettings(zenoh_connect=[endpoint])) as client:
            client.wait_for_worker(10)
            assert client.request(*images[0], timeout=60).status == "no_estimate"
            first, second = (client.publisher.encode(*images[i]) for i in (1, 2))
            client.publisher.publish(second[1])
            time.sleep(0.6)
            client.publisher.publish(first[1])
            answers = {seq: client.result(seq, timeout=60) for seq in (1, 2)}
            assert answers[1].status == "ok" and answers[1].header.prev_seq == 0
            stale = answers[2]
            assert stale.status == "stale" and stale.header.late_ms >= 600 - 50, stale.header
            assert "over max_age_ms 300" in stale.reason
            # the chain goes on across the stale frame: the next frame pairs with frame 1, without a reset
            after = client.request(*images[3], timeout=60)
            assert after.status == "ok" and after.header.prev_seq == 1 and not after.reset
        metrics = scrape(worker.metrics_port)
        assert gauge(metrics, "egomotion_worker_drop_ratio", "w-stale") == pytest.approx(1 / 4, abs=1e-3)
        assert gauge(metrics, "egomotion_worker_backlog_frames", "w-stale") == 0
        assert 'egomotion_worker_answers_total{status="stale",worker_id="w-stale"} 1.0' in metrics
        assert worker.status()["stats"]["stale"] == 1 and worker.status()["drop_ratio"] == pytest.approx(0.25, abs=1e-3)


def test_no_vehicle_starves_while_another_floods_the_worker(clip):
    camera, images = clip
    endpoint = free_endpoint()
    with start_router(endpoint), Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-fair", max_queue=4,
                                                       **FAST)):
        settings = StreamSettings(zenoh_connect=[endpoint])
        session = open_session(settings)
        rates = {"hog": 100.0, "car-a": 10.0, "car-b": 10.0}  # the hog sends ten times as many frames
        pubs = {v: FramePublisher(v, camera, settings, session) for v in rates}
        answers: dict[tuple[str, int], str] = {}
        from clients.stream import ResultSubscriber

        subscriber = ResultSubscriber("*", settings, session,
                                      callback=lambda r: answers.setdefault((r.vehicle_id, r.seq), r.status))
        try:
            for pub in pubs.values():
                pub.wait_for_worker(10)
            seconds = 3.0
            payloads = {v: [pub.encode(*images[i % len(images)]) for i in range(int(seconds * rates[v]))]
                        for v, pub in pubs.items()}

            def stream(vehicle: str) -> None:
                started = time.monotonic()
                for i, (_, payload) in enumerate(payloads[vehicle]):
                    time.sleep(max(0.0, started + i / rates[vehicle] - time.monotonic()))
                    pubs[vehicle].publish(payload)

            threads = [threading.Thread(target=stream, args=(v,)) for v in rates]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
            sent = {(v, seq) for v, items in payloads.items() for seq, _ in items}
            wait_until(lambda: sent <= set(answers), 60, "an answer to every frame")
        finally:
            subscriber.close()
            for pub in pubs.values():
                pub.close()
            session.close()
    estimated = {v: sum(1 for (vehicle, _), s in answers.items() if vehicle == v and s in ("ok", "no_estimate"))
                 for v in rates}
    dropped = {v: sum(1 for (vehicle, _), s in answers.items() if vehicle == v and s in ("stale", "overloaded"))
               for v in rates}
    assert dropped["hog"] > 0, "the hog must overload the worker for this test to mean anything"
    for vehicle in ("car-a", "car-b"):  # the others are served while it floods
        if estimated[vehicle] >= len(payloads[vehicle]) - 2:
            # (nearly) every frame estimated: the hog had only the turns this car did not need; a frame or two
            # superseded while the machine stalled is no starvation (29 of 30 failed the ratio on a quiet machine)
            continue
        # round-robin, one frame estimated a turn: where a car lost frames, the hog's ten times the frames bought
        # it no more turns than that car had
        assert estimated["hog"] <= 1.5 * estimated[vehicle] + 2, estimated
        assert estimated[vehicle] >= max(2, 0.6 * estimated["hog"]), estimated


def test_the_motion_prior_restarts_after_a_dropped_frame(clip):
    """Frames 1, 2 and 4, 5 are dropped (``stale``: superseded), so frame 3 pairs with 0 and frame 6 with 3: the pair
    (3, 6) spans as many frames as (0, 3), but a dropped frame breaks the chain, so it is not guided by that motion:
    it is guided by its own sparse estimate, exactly as the offline unguided step."""
    camera, images = clip
    endpoint = free_endpoint()
    settings = WorkerSettings(zenoh_connect=[endpoint], worker_id="w-prior", hypotheses=30, max_age_ms=0,
                              reorder_wait_ms=5000, prepare_ahead=False)
    with start_router(endpoint), Worker(settings):
        with VehicleClient("car-prior", camera, StreamSettings(zenoh_connect=[endpoint])) as client:
            client.wait_for_worker(10)
            payloads = [client.publisher.encode(*image)[1] for image in images[:7]]
            client.publisher.publish(payloads[0])
            client.result(0, timeout=60)
            answers = {}
            for hole, after in ((1, (2, 3)), (4, (5, 6))):
                for seq in after:  # held behind the hole, then released together with it: the newest is served
                    client.publisher.publish(payloads[seq])
                time.sleep(0.3)
                client.publisher.publish(payloads[hole])
                answers.update({seq: client.result(seq, timeout=60) for seq in (hole, *after)})
    assert [answers[s].status for s in (1, 2, 4, 5)] == ["stale"] * 4
    assert answers[3].header.prev_seq == 0 and answers[6].header.prev_seq == 3
    assert "estimator_sparse_guide" in answers[6].header.timings_ms  # no prior: its own sparse guide
    offline = estimator_from_settings(settings)
    pose_03 = offline.step(images[0][0], images[0][1], images[3][0], camera, guide=UNGUIDED).pose
    unguided = offline.step(images[3][0], images[3][1], images[6][0], camera, guide=UNGUIDED).pose
    guided = offline.step(images[3][0], images[3][1], images[6][0], camera, guide=PairGuide(prior=pose_03)).pose
    np.testing.assert_array_equal(answers[3].pose, pose_03)
    np.testing.assert_array_equal(answers[6].pose, unguided)
    assert not np.array_equal(unguided, guided)  # the test could tell a guided pair from an unguided one


def test_a_vehicle_beyond_max_vehicles_has_each_frame_answered_refused(clip):
    camera, images = clip
    endpoint = free_endpoint()
    with start_router(endpoint), Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-full", max_vehicles=1,
                                                       **FAST)) as worker:
        settings = StreamSettings(zenoh_connect=[endpoint])
        with VehicleClient("car-in", camera, settings) as served:
            served.wait_for_worker(10)
            wait_until(lambda: worker.status()["owned_vehicles"] == ["car-in"], 10, "car-in served")
            with VehicleClient("car-out", camera, settings) as refused:
                refused.wait_for_worker(10)  # subscribed to, only to be answered
                wait_until(lambda: worker.status()["refused_vehicles"] == ["car-out"], 10, "car-out refused")
                answer = refused.request(*images[0], timeout=30)
                assert answer.status == "refused" and "max_vehicles" in answer.reason
                assert served.request(*images[0], timeout=60).status == "no_estimate"
    assert worker.status()["stats"]["refused"] == 1


def test_an_sdk_from_before_the_drop_statuses_gets_them_as_skipped(clip):
    camera, images = clip
    endpoint = free_endpoint()
    with start_router(endpoint), Worker(WorkerSettings(zenoh_connect=[endpoint], worker_id="w-old", max_vehicles=1,
                                                       legacy_drop_status=True, **FAST)) as worker:
        settings = StreamSettings(zenoh_connect=[endpoint])
        with VehicleClient("car-in", camera, settings) as served:
            served.wait_for_worker(10)
            wait_until(lambda: worker.status()["owned_vehicles"] == ["car-in"], 10, "car-in served")
            with VehicleClient("car-out", camera, settings) as refused:
                refused.wait_for_worker(10)
                answer = refused.request(*images[0], timeout=30)
    assert answer.status == "skipped" and answer.reason.startswith("refused: ")
    assert "late_ms" not in answer.message.header.model_dump()  # the header an older schema reads


def test_the_drop_statuses_travel_with_late_ms_and_leave_the_older_header_unchanged():
    from egomotion.protocol import DROP_STATUSES, ResultHeader, decode_result, encode_result

    assert DROP_STATUSES == ("stale", "overloaded", "refused")
    stale = decode_result(encode_result(ResultHeader(vehicle_id="car-1", seq=3, status="stale", reason="r",
                                                     worker_id="w", late_ms=612.5))).header
    assert stale.status == "stale" and stale.late_ms == 612.5
    ok = ResultHeader(vehicle_id="car-1", seq=3, status="ok", worker_id="w")
    assert "late_ms" not in ok.model_dump(mode="json")  # absent unless set: older receivers read it as before
    with pytest.raises(ValueError):
        ResultHeader(vehicle_id="car-1", seq=3, status="stale", worker_id="w", late_ms=-1.0)
