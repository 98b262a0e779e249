"""A worker that adapts each vehicle's model in the background (``adapt_vehicles``): a real KITTI stream over a
loopback router, real rounds of training (a few steps), the swap judged on held-back frames.

A round that lowers the held-back photometric loss swaps the vehicle's weights (the pose check off): its next answer
reports the round and carries the new ``model_id``, another vehicle keeps the worker's. A round that does not lower
it by the margin, and one that fails, keep the old weights, and the vehicle is served on throughout."""
from __future__ import annotations

import queue
import shutil
import threading
import time
from pathlib import Path

import pytest
from pydantic import ValidationError

from clients.stream import VehicleClient
from egomotion.data.kitti import open_kitti_sequence
from egomotion.estimator_options import EstimatorOptions
from egomotion.images import resize
from egomotion.settings.streaming import StreamSettings, WorkerSettings
from egomotion.transport import start_router
from stream_support import free_endpoint, wait_until
from egomotion.train.online import PoseReferee
from worker.adaptation import Adapter, Pacer
from worker.worker import Worker

SIZE = (448, 128)
FRAMES, HELD_BACK = 12, 2  # a round on 12 frames: 9 trained on (16 pairs both ways), the last 2 pairs held back


@pytest.fixture(scope="module")
def clip(sample_root):
    sequence = open_kitti_sequence(sample_root, "06").truncated(FRAMES + 4)
    frames = [sequence.frame(i) for i in range(len(sequence))]
    return sequence.camera.scaled(*SIZE), [(resize(f.left, *SIZE), resize(f.right, *SIZE)) for f in frames]


@pytest.fixture(scope="module")
def learned(one_torch_thread):
    return EstimatorOptions(frontend="learned", size="448x128", hypotheses=30).build()


def adapting(endpoint: str, worker_id: str, tmp_path, **options) -> WorkerSettings:
    """A worker that answers every frame (in order, never stale on a loaded machine) and adapts after FRAMES."""
    values = dict(zenoh_connect=[endpoint], worker_id=worker_id, frontend="learned", hypotheses=30,
                  behind_policy="queue", max_age_ms=0, adapt_vehicles=True, adapt_frames=FRAMES,
                  adapt_held_back=HELD_BACK, adapt_minutes=1.0, adapt_cpu_share=1.0, adapt_dir=str(tmp_path / "adapt"))
    return WorkerSettings(**{**values, **options})


def round_of(worker: Worker, vehicle: str, count: int = 1) -> dict:
    """The vehicle's last round's report once ``count`` rounds of it ended (the worker's status says so)."""
    wait_until(lambda: worker.status()["stats"].get("adaptation_swapped", 0)
               + worker.status()["stats"].get("adaptation_kept", 0)
               + worker.status()["stats"].get("adaptation_failed", 0) >= count
               and vehicle in worker.status()["adaptation"]["vehicles"], 120, f"round {count} of {vehicle}",
               interval=0.2)
    return worker.status()["adaptation"]["vehicles"][vehicle]


def test_a_round_that_lowers_the_held_back_loss_swaps_that_vehicles_weights(clip, learned, tmp_path):
    camera, images = clip
    endpoint = free_endpoint()
    base = learned.frontend.model_id
    # margin 0: any fall swaps (12 steps on these frames lower the held-back loss: docs/streaming.md has figures).
    # The pose check off: this test is about the swap itself; whether 12 steps' weights agree better with the
    # classical front end on 2 held-back pairs is the data's call (tests/train/test_online_adapt.py runs the check)
    settings = adapting(endpoint, "w-adapt", tmp_path, adapt_steps=12, adapt_margin=0.0, adapt_pose_check=False)
    with start_router(endpoint), Worker(settings, estimator=learned) as worker:
        car, other = (VehicleClient(v, camera, StreamSettings(zenoh_connect=[endpoint])) for v in ("car", "other"))
        try:
            car.wait_for_worker(10)
            answers = [car.request(*images[i], timeout=60) for i in range(FRAMES)]  # the round starts at the last
            assert {a.header.model_id for a in answers} == {base} and all(a.adaptation is None for a in answers)
            during = [other.request(*images[i], timeout=60) for i in range(3)]  # served while the round runs
            report = round_of(worker, "car")
            after = car.request(*images[FRAMES], timeout=60)
            later = car.request(*images[FRAMES + 1], timeout=60)
            beside = other.request(*images[3], timeout=60)
            status = worker.status()
            weights = list((tmp_path / "adapt").glob("*/model.ckpt"))  # the vehicle's own, while it is served
        finally:
            car.close()
            other.close()
        wait_until(lambda: not list((tmp_path / "adapt").iterdir()), 30, "the weights of the vehicle gone to go")
    assert report["outcome"] == "swapped", report
    assert report["photometric_after"] <= report["photometric_before"]
    assert "pose_before" not in report and "kept_reason" not in report  # no check ran: the report of before it
    assert report["previous_model_id"] == base != report["model_id"]
    assert report["steps"] == 12 and report["train_pairs"] == 2 * (FRAMES - HELD_BACK - 2)
    assert report["held_back_pairs"] == 2 * HELD_BACK and (report["first_seq"], report["last_seq"]) == (0, FRAMES - 1)
    # the first answer after the swap reports it and is the new weights' estimate; the next ones stay on them
    assert after.status == "ok" and after.adaptation is not None and after.adaptation.outcome == "swapped"
    assert after.header.model_id == later.header.model_id == report["model_id"] and later.adaptation is None
    assert later.status == "ok" and not after.reset  # the pairing went on across the swap
    # the other vehicle was served meanwhile, and keeps the worker's weights
    assert [a.status for a in during] == ["no_estimate", "ok", "ok"] and beside.status == "ok"
    assert {a.header.model_id for a in [*during, beside]} == {base} and status["model_id"] == base
    assert status["stats"]["adaptation_swapped"] == 1 and len(weights) == 1
    assert status["adaptation"]["vehicles"]["car"]["model_id"] == report["model_id"]


def test_a_round_that_does_not_lower_it_enough_and_a_failed_round_keep_the_weights(clip, learned, tmp_path):
    camera, images = clip
    endpoint = free_endpoint()
    base = learned.frontend.model_id
    # margin 0.99: the loss would have to fall by 99 %, which one step never does (the pose check, on by default,
    # then never runs: it judges only weights that passed the photometric test)
    settings = adapting(endpoint, "w-keep", tmp_path, adapt_steps=1, adapt_margin=0.99, adapt_frames=6,
                        adapt_held_back=2)
    with start_router(endpoint), Worker(settings, estimator=learned) as worker:
        car = VehicleClient("car", camera, StreamSettings(zenoh_connect=[endpoint]))
        try:
            car.wait_for_worker(10)
            answers = [car.request(*images[i], timeout=60) for i in range(6)]
            kept = round_of(worker, "car")
            answer = car.request(*images[6], timeout=60)
            # the rounds' folder is a file now: the next round cannot write, and fails
            shutil.rmtree(tmp_path / "adapt")
            (tmp_path / "adapt").write_text("not a folder")
            answers += [answer, *(car.request(*images[i], timeout=60) for i in range(7, 12))]
            failed = round_of(worker, "car", count=2)
            after_failure = car.request(*images[12], timeout=60)
        finally:
            car.close()
        stats = worker.status()["stats"]
    assert kept["outcome"] == "kept" and kept["model_id"] == kept["previous_model_id"] == base
    assert kept["kept_reason"] == "photometric" and "pose_before" not in kept
    assert answer.adaptation.outcome == "kept" and answer.header.model_id == base and answer.status == "ok"
    assert answer.adaptation.kept_reason == "photometric"  # through the protocol to the SDK
    assert failed["outcome"] == "failed" and failed["model_id"] == base and failed["error"]
    assert after_failure.status == "ok" and after_failure.adaptation.outcome == "failed"
    assert after_failure.header.model_id == base
    assert stats["adaptation_kept"] == 1 and stats["adaptation_failed"] == 1
    assert [a.status for a in answers] == ["no_estimate", *["ok"] * 11]  # every frame estimated, none lost


def test_a_vehicle_that_goes_away_stops_its_round_and_leaves_no_weights(clip, learned, tmp_path):
    camera, images = clip
    endpoint = free_endpoint()
    settings = adapting(endpoint, "w-gone", tmp_path, adapt_steps=100_000, adapt_minutes=60.0, adapt_frames=6)
    with start_router(endpoint), Worker(settings, estimator=learned) as worker:
        car = VehicleClient("car", camera, StreamSettings(zenoh_connect=[endpoint]))
        try:
            car.wait_for_worker(10)
            for i in range(6):
                car.request(*images[i], timeout=60)
            wait_until(lambda: worker.status()["adaptation"]["running"] == "car", 30, "the round to start")
        finally:
            car.close()  # its token goes: the worker releases the vehicle
        started = time.monotonic()
        wait_until(lambda: worker.status()["adaptation"]["running"] is None, 60, "the round to stop", interval=0.1)
        stopped_s = time.monotonic() - started
        status = worker.status()
    assert stopped_s < 30  # within a training step or a frame read of the release, not after its hour
    assert status["adaptation"] == {"rounds": 0, "running": None, "waiting": [], "vehicles": {}}
    assert not any(key.startswith("adaptation_") for key in status["stats"])
    assert list((tmp_path / "adapt").iterdir()) == []  # the round's folder went with it


def test_a_swap_on_probation_is_rolled_back_when_the_frames_after_it_find_it_worse(clip, learned, tmp_path):
    camera, images = clip
    base = str(learned.frontend.checkpoint)

    def build(checkpoint: str):
        return EstimatorOptions(frontend="learned", checkpoint=checkpoint, size="448x128", hypotheses=30).build()

    # the referee is the worker's own weights: they agree with it exactly, so any weights a round trained agree
    # worse on the frames after their swap (the swap itself is photometric only: the pose check is off)
    settings = adapting("tcp/127.0.0.1:1", "w-probation", tmp_path, adapt_steps=12, adapt_margin=0.0,
                        adapt_pose_check=False)  # the first test's round, which swaps
    delivered: queue.Queue = queue.Queue()
    adapter = Adapter(settings, learned, build, lambda vehicle, outcome: delivered.put(outcome), "w-probation",
                      referee=PoseReferee(build, build(base))).start()
    try:
        vehicle = adapter.vehicle()

        def drive(first_seq: int, model_id: str):  # the clip's first FRAMES frames as frames first_seq on
            for i in range(FRAMES):
                adapter.keep("car", vehicle, first_seq + i, *images[i], camera, restart=i == 0, model_id=model_id)
            return delivered.get(timeout=300)

        swap = drive(0, learned.frontend.model_id)
        assert swap.report.outcome == "swapped" and swap.report.probation is None
        assert adapter.apply("car", vehicle, swap) is True
        swapped = vehicle.checkpoint
        assert vehicle.previous == base and vehicle.adapted and Path(swapped).is_file()
        verdict = drive(FRAMES, swap.report.model_id)  # a ring of new frames: the next round, which first judges the swap
        report = verdict.report
        assert report.outcome == "rolled_back" and report.steps == 0, report
        assert report.probation.verdict == "rolled_back"
        assert report.probation.pose_swapped > report.probation.pose_previous == pytest.approx(0.0, abs=1e-6)
        assert report.model_id == learned.frontend.model_id == report.probation.previous_model_id
        assert report.previous_model_id == report.probation.swapped_model_id == swap.report.model_id
        assert (report.first_seq, report.last_seq) == (FRAMES, 2 * FRAMES - 1)
        assert adapter.apply("car", vehicle, verdict) is True  # the processing thread swaps the estimator back
        assert verdict.estimator.frontend.model_id == learned.frontend.model_id
        assert vehicle.checkpoint == base and not vehicle.adapted and vehicle.previous is None
        assert not Path(swapped).exists() and Path(base).is_file()  # the round's weights go, never the worker's
        assert adapter.status()["vehicles"]["car"]["outcome"] == "rolled_back"
        assert "probation" in verdict.report.model_dump()  # on the wire
    finally:
        adapter.stop()


def test_adaptation_needs_the_learned_front_end_and_frames_to_train_on_besides_the_held_back_ones():
    with pytest.raises(ValidationError, match="adapt_vehicles adapts the learned front end's model"):
        WorkerSettings(adapt_vehicles=True)
    with pytest.raises(ValidationError, match=r"at least adapt_held_back \+ 3 \(11\)"):
        WorkerSettings(frontend="learned", adapt_vehicles=True, adapt_frames=10, adapt_held_back=8)


def test_the_pacer_rests_its_share_of_each_step_and_stops_at_once_when_cancelled():
    cancel = threading.Event()
    pacer = Pacer(0.25, cancel)  # a quarter of the wall time: rests three times what a step took
    time.sleep(0.05)  # the "step"
    started = time.perf_counter()
    assert pacer(1) is False
    assert 0.12 <= time.perf_counter() - started < 1.0
    time.sleep(0.2)
    threading.Timer(0.05, cancel.set).start()
    started = time.perf_counter()
    assert pacer(2) is True  # would rest 0.6 s: the cancel ends it
    assert time.perf_counter() - started < 0.4
    with pytest.raises(ValueError):
        Pacer(0.0, cancel)
