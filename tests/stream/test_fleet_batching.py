"""Batched inference across vehicles: the learned front end run once for several pairs gives each pair's own answer.

Measured here (onnxruntime on the CPU, 448x128): the batched flow and disparity equal the one-pair ones bit for bit,
so the poses are identical; the test asserts exact equality."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from clients.stream import VehicleClient
from egomotion.batched import BatchedPair, batches, joins_batch, measure_batch
from egomotion.data.kitti import open_kitti_sequence
from egomotion.estimator_options import EstimatorOptions
from egomotion.guide import PairGuide
from egomotion.images import resize
from egomotion.odometry import SequenceOdometry
from egomotion.settings.streaming import StreamSettings, WorkerSettings
from egomotion.transport import start_router
from stream_support import free_endpoint
from worker.worker import Worker, estimator_from_settings

SIZE = (448, 128)


@pytest.fixture(scope="module")
def clip(sample_root):
    sequence = open_kitti_sequence(sample_root, "06").truncated(6)
    frames = [sequence.frame(i) for i in range(len(sequence))]
    return sequence.camera.scaled(*SIZE), [(resize(f.left, *SIZE), resize(f.right, *SIZE)) for f in frames]


@pytest.fixture(scope="module")
def learned(one_torch_thread):
    return EstimatorOptions(frontend="learned", size="448x128", hypotheses=30).build()


def test_a_batched_measure_equals_each_pair_measured_alone(clip, learned):
    camera, images = clip
    prepared = learned.prepare(*images[2], camera)  # one pair's disparity done ahead, the others' in the batch
    prior = learned.step(images[3][0], images[3][1], images[4][0], camera).pose  # a motion prior, as a chain's
    pairs = [BatchedPair(images[0][0], images[0][1], images[1][0], camera, prior=prior),
             BatchedPair(images[2][0], images[2][1], images[3][0], camera, prepared, prior),
             BatchedPair(images[4][0], images[4][1], images[5][0], camera, prior=prior)]
    batched = measure_batch(learned, pairs)
    for pair, measurement in zip(pairs, batched):
        alone = learned.measure(pair.left_t, pair.right_t, pair.left_t1, camera, prepared=pair.prepared,
                                guide=PairGuide(prior=pair.prior))
        np.testing.assert_array_equal(measurement.output.flow, alone.output.flow)
        np.testing.assert_array_equal(measurement.output.disparity, alone.output.disparity)
        np.testing.assert_array_equal(learned.solve(measurement).pose, learned.solve(alone).pose)
        np.testing.assert_array_equal(measurement.guide, prior)
        assert measurement.timings_ms["batch_pairs"] == 3 and "flow_prior" in measurement.timings_ms
    assert "disparity" not in batched[1].timings_ms and "prepared_ahead" in batched[1].timings_ms
    # a chain's restart is guided by its own sparse estimate, a one-pair measure's work: it does not join a batch
    assert joins_batch(learned, PairGuide(prior=prior)) and not joins_batch(learned, PairGuide())


def test_only_a_front_end_that_batches_batches(clip):
    classical = EstimatorOptions(size="448x128", hypotheses=30).build()
    assert not batches(classical) and not joins_batch(classical, PairGuide(prior=np.eye(4)))
    camera, images = clip
    with pytest.raises(ValueError, match="does not batch"):
        measure_batch(classical, [BatchedPair(images[0][0], images[0][1], images[1][0], camera)])


def test_a_worker_batches_the_frames_of_several_vehicles_and_answers_each_as_alone(clip, learned):
    camera, images = clip
    endpoint = free_endpoint()
    vehicles = ["car-0", "car-1", "car-2"]
    settings = WorkerSettings(zenoh_connect=[endpoint], worker_id="w-batch", frontend="learned", hypotheses=30,
                              batch_size=3, batch_wait_ms=1000, max_age_ms=0, prepare_ahead=False)
    answers: dict[str, list] = {}
    with start_router(endpoint), Worker(settings, estimator=learned) as worker:
        clients = [VehicleClient(v, camera, StreamSettings(zenoh_connect=[endpoint])) for v in vehicles]
        try:
            for client in clients:
                client.wait_for_worker(10)

            def drive(k: int, client: VehicleClient) -> None:  # lockstep, each vehicle its own part of the clip
                answers[client.vehicle_id] = [client.request(*images[(k + i) % len(images)], timeout=120)
                                              for i in range(3)]

            threads = [threading.Thread(target=drive, args=(k, c)) for k, c in enumerate(clients)]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
        finally:
            for client in clients:
                client.close()
        stats = worker.status()["stats"]
    assert stats["batches"] >= 1 and stats["batched_pairs"] > stats["batches"]
    offline = estimator_from_settings(settings)
    batched_answers = 0
    for k, vehicle in enumerate(vehicles):
        results = answers[vehicle]
        assert [r.status for r in results] == ["no_estimate", "ok", "ok"]
        # each vehicle's answers are its own sequence's: the first pair guided by its own sparse estimate, the
        # second by the first's motion
        odometry = SequenceOdometry(offline)
        for i in range(3):
            frame = images[(k + i) % len(images)]
            if i == 0:
                odometry.begin(i, frame[0], frame[1], camera)
                continue
            motion = offline.solve(odometry.measure(i, frame[0], camera))
            odometry.advance(i, frame[0], frame[1], camera, motion)
            np.testing.assert_array_equal(results[i].pose, motion.pose)
            batched_answers += results[i].header.timings_ms.get("estimator_batch_pairs", 1) > 1
    assert batched_answers >= 2  # answers that came out of a shared forward, each equal to its pair alone
    assert not any(r.header.timings_ms.get("estimator_batch_pairs", 1) > 1 for r in
                   (answers[v][1] for v in vehicles))  # the restarts were measured alone
