"""Streaming benchmark: frames/s and end-to-end latency through a zenoh router, against the offline Estimator
on the same frames in the same run.

    python -m benchmarks.stream [--frames 12] [--modes 448x128,native] [--rate 10] [--json OUT]

For each mode (frames sent at 448x128 and processed at 448x128; native KITTI frames processed natively):
1. lockstep: a worker subprocess (``egomotion worker``) behind an embedded router; the vehicle (``VehicleClient``)
   sends the next frame when the previous answer arrived. Just before each frame is sent, the offline reference
   ``Estimator.step`` runs the same pair in this process, after a wait that lets the worker finish preparing its
   next step (so both see the same CPU phase and neither shares it). End-to-end latency = ``send()`` called -> result
   received, so it includes PNG encoding, zenoh both ways, decoding, the estimator and the result codecs;
2. paced: the same frames at ``--rate`` Hz (default policy: skip to the newest frame when behind).
Also the raw zenoh figure: one-way time of a 1.4 MiB payload through the router.

The figures: overhead = median over frames of (e2e latency / offline time of the same pair) - 1 (target <= 10 % at 448x128), also measured frame by frame
as the time a frame spends outside ``Estimator.step`` (e2e latency minus the worker's estimator time for that same
frame, so CPU noise between the passes cancels; the worker's default ``prepare_ahead`` computes a step's disparity
before its frame arrives, so that time is in neither), and paced p99 / offline p50 (target < 2). On a shared CPU the numbers are noisy: say so when you quote them.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.common import REPO, format_table, machine_description, write_json


def percentiles(values_ms: list[float]) -> dict[str, float | None]:
    if not values_ms:
        return {"p50": None, "p99": None, "mean": None}
    a = np.asarray(values_ms)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean())}


def zenoh_one_way_ms(endpoint: str, size: int = 1_400_000, repeats: int = 30) -> dict:
    """Publisher and subscriber in two client sessions of this process, through the router."""
    import zenoh

    from egomotion.settings.streaming import StreamSettings
    from egomotion.transport import open_session

    settings = StreamSettings(zenoh_connect=[endpoint])
    sender, receiver = open_session(settings), open_session(settings)
    arrived = threading.Event()
    stamps: list[float] = []

    def on_sample(sample) -> None:
        sample.payload.to_bytes()
        stamps.append(time.perf_counter())
        arrived.set()

    subscriber = receiver.declare_subscriber("bench/payload", on_sample)
    publisher = sender.declare_publisher("bench/payload", congestion_control=zenoh.CongestionControl.BLOCK)
    deadline = time.monotonic() + 5
    while not publisher.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    payload = os.urandom(size)
    times = []
    for i in range(repeats + 3):
        arrived.clear()
        started = time.perf_counter()
        publisher.put(payload)
        if arrived.wait(5) and i >= 3:  # the first few warm the links up
            times.append((stamps[-1] - started) * 1e3)
    subscriber.undeclare()
    publisher.undeclare()
    sender.close()
    receiver.close()
    return {"payload_bytes": size, **percentiles(times)}


def load_frames(data: Path, sequence_name: str, count: int):
    from egomotion.data.kitti import open_kitti_sequence

    sequence = open_kitti_sequence(data, sequence_name).truncated(count)
    return sequence.camera, [sequence.frame(i) for i in range(len(sequence))]


def offline_estimator(camera, frames, size: str, args):
    from egomotion.settings.streaming import WorkerSettings
    from worker.worker import estimator_from_settings

    estimator = estimator_from_settings(WorkerSettings(size=size, hypotheses=args.hypotheses))
    estimator.step(frames[0].left, frames[0].right, frames[1].left, camera)  # warm-up, like the worker's first pair
    return estimator


def timed_step(odometry, camera, a, b):
    """ms of one offline ``Estimator.step`` of the pair (``a``, ``b``) guided as the worker guides it (``odometry``:
    the :class:`egomotion.odometry.SequenceOdometry` of the pairs before), and its Motion."""
    started = time.perf_counter()
    guide = odometry.guide(a.index, b.index)
    motion = odometry.estimator.step(a.left, a.right, b.left, camera, guide=guide)
    odometry.record(a.index, b.index, motion)
    return (time.perf_counter() - started) * 1e3, motion


def start_worker(endpoint: str, size: str, args) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, "-m", "egomotion", "worker", "--connect", endpoint, "--worker-id", f"bench-{size}",
         "--size", size, "--hypotheses", str(args.hypotheses), "--connect-wait", "10"],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def warm_up(endpoint: str, camera, frames, send_size) -> None:
    """Two frames through the fresh worker: its first estimate pays one-off costs (allocations, caches)."""
    from clients.stream import VehicleClient
    from egomotion.settings.streaming import StreamSettings

    with VehicleClient("bench-warmup", camera, StreamSettings(zenoh_connect=[endpoint], result_timeout_s=300),
                       send_size=send_size) as client:
        client.wait_for_worker(120)
        for frame in frames[:2]:
            client.request(frame.left, frame.right)


def stream_run(endpoint: str, camera, frames, send_size, rate: float | None, vehicle: str,
               offline=None) -> dict:
    """One pass over the frames as a new vehicle; lockstep when ``rate`` is None. The first frame (it only starts
    the pairing) is left out of the figures.

    With ``offline`` (lockstep only) the offline Estimator runs the same pair just before each frame is sent, so
    that both see the same phase of a drifting CPU. Before it, the benchmark waits 1.5x the previous offline
    time: the worker prepares the next step between frames (``prepare_ahead``) and must be idle again, or the
    offline step would share the CPU with it. Neither wait nor offline step counts in the streamed figures."""
    from clients.stream import ResultTimeout, VehicleClient
    from egomotion.odometry import SequenceOdometry
    from egomotion.settings.streaming import StreamSettings

    settings = StreamSettings(zenoh_connect=[endpoint], result_timeout_s=120)
    results = {}
    offline_times: list[float] = []
    # the offline steps' sequence: each pair guided by the one before, as in the worker
    odometry = None if offline is None else SequenceOdometry(offline)
    aside = 0.0  # seconds spent on offline steps and waits, taken out of the streamed wall time
    with VehicleClient(vehicle, camera, settings, send_size=send_size) as client:
        client.wait_for_worker(120)
        started = time.perf_counter()
        if rate is None:
            for i, frame in enumerate(frames):
                if offline is not None and i > 0:
                    t0 = time.perf_counter()
                    time.sleep(0.01 + 1.5e-3 * (offline_times[-1] if offline_times else 100.0))
                    step_ms, _ = timed_step(odometry, camera, frames[i - 1], frame)
                    offline_times.append(step_ms)
                    aside += time.perf_counter() - t0
                result = client.request(frame.left, frame.right)
                results[result.seq] = result
        else:
            sent = []
            for i, frame in enumerate(frames):
                delay = started + i / rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                sent.append(client.send(frame.left, frame.right))
            for seq in sent:
                try:
                    results[seq] = client.result(seq, timeout=120)
                except ResultTimeout:
                    pass
        wall = time.perf_counter() - started - aside
    ordered = [results[s] for s in sorted(results)]
    answered = ordered[1:]
    latencies = [r.latency_s * 1e3 for r in answered if r.latency_s is not None and r.status in ("ok", "no_estimate")]
    ratios = [r.latency_s * 1e3 / t for r, t in zip(answered, offline_times) if r.latency_s is not None]
    return {
        "offline_ms": percentiles(offline_times), "e2e_over_offline_p50": float(np.median(ratios)) if ratios else None,
        "frames": len(frames), "wall_s": wall, "frames_per_s": len(frames) / wall,
        "estimated": sum(r.status in ("ok", "no_estimate") for r in answered),
        "skipped": sum(r.status == "skipped" for r in answered), "errors": sum(r.status == "error" for r in answered),
        "latency_ms": percentiles(latencies),
        "worker_ms": percentiles([r.header.timings_ms.get("worker_total", 0.0) for r in answered
                                  if r.status in ("ok", "no_estimate")]),
        # time each frame spent outside Estimator.step (codecs, zenoh, queues): immune to the CPU's mood swings
        "outside_estimator_ms": percentiles([r.latency_s * 1e3 - r.header.timings_ms.get("estimator_total", 0.0)
                                             for r in answered if r.status == "ok" and r.latency_s is not None]),
    }


def bench_mode(mode: str, endpoint: str, camera, frames, args) -> dict:
    send_size = (448, 128) if mode == "448x128" else None
    size = "448x128" if mode == "448x128" else "native"
    estimator = offline_estimator(camera, frames, size, args)
    worker = start_worker(endpoint, size, args)
    try:
        warm_up(endpoint, camera, frames, send_size)
        lockstep = stream_run(endpoint, camera, frames, send_size, None, f"bench-{mode}-lockstep", estimator)
        paced = stream_run(endpoint, camera, frames, send_size, args.rate, f"bench-{mode}-paced")
    finally:
        worker.terminate()
        worker.wait(30)
    offline = lockstep["offline_ms"]
    return {
        "mode": mode, "offline_ms": offline, "lockstep": lockstep, "paced": paced, "rate_hz": args.rate,
        "overhead_percent": 100.0 * (lockstep["e2e_over_offline_p50"] - 1.0),
        "outside_estimator_percent": 100.0 * lockstep["outside_estimator_ms"]["p50"] / offline["p50"],
        "paced_p99_over_offline": (paced["latency_ms"]["p99"] or float("nan")) / offline["p50"],
        "frame_bytes_png": frame_bytes(camera, frames[0], send_size),
    }


def frame_bytes(camera, frame, send_size) -> int:
    from egomotion.images import resize
    from egomotion.protocol import encode_frame

    left, right, cam = frame.left, frame.right, camera
    if send_size is not None:
        left, right, cam = resize(left, *send_size), resize(right, *send_size), camera.scaled(*send_size)
    return len(encode_frame("bench", 0, left, right, cam))


def _free_endpoint() -> str:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def run(argv: list[str] | None = None) -> int:
    from egomotion.data.sample import sample_root
    from egomotion.transport import start_router

    parser = argparse.ArgumentParser(prog="python -m benchmarks.stream", description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(sample_root()), help="KITTI root (default: the bundled sample)")
    parser.add_argument("--sequence", default="06")
    parser.add_argument("--frames", type=int, default=12, help="frames per pass (default 12)")
    parser.add_argument("--modes", default="448x128,native", help="comma list of 448x128 and/or native")
    parser.add_argument("--rate", type=float, default=10.0, help="paced input rate in Hz (default 10)")
    parser.add_argument("--hypotheses", type=int, default=100, help="RANSAC hypotheses (default 100)")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)

    camera, frames = load_frames(Path(args.data), args.sequence, args.frames)
    endpoint = _free_endpoint()
    report = {"machine": machine_description(), "frames": len(frames), "sequence": args.sequence, "modes": []}
    with start_router(endpoint):
        report["zenoh_1_4MiB_one_way_ms"] = zenoh_one_way_ms(endpoint)
        for mode in [m.strip() for m in args.modes.split(",") if m.strip()]:
            if mode not in ("448x128", "native"):
                parser.error(f"unknown mode {mode!r}")
            print(f"[{mode}] offline, lockstep and {args.rate:g} Hz passes over {len(frames)} frames ...",
                  file=sys.stderr, flush=True)
            report["modes"].append(bench_mode(mode, endpoint, camera, frames, args))

    z = report["zenoh_1_4MiB_one_way_ms"]
    print(f"machine: {report['machine']} (shared, noisy)")
    print(f"zenoh through the router, 1.4 MiB one way: p50 {z['p50']:.2f} ms, p99 {z['p99']:.2f} ms")
    rows = []
    for m in report["modes"]:
        lock, paced = m["lockstep"], m["paced"]
        rows.append([m["mode"], m["frame_bytes_png"], m["offline_ms"]["p50"], lock["latency_ms"]["p50"],
                     lock["latency_ms"]["p99"], lock["frames_per_s"], f"{m['overhead_percent']:+.1f} %",
                     lock["outside_estimator_ms"]["p50"], f"{m['outside_estimator_percent']:.1f} %",
                     paced["latency_ms"]["p50"], paced["latency_ms"]["p99"], f"{paced['skipped']}/{paced['frames'] - 1}",
                     m["paced_p99_over_offline"]])
    print(format_table(["frames", "msg bytes", "offline p50 ms", "e2e p50 ms", "e2e p99 ms", "lockstep fps",
                        "e2e/offline-1", "outside est. ms", "outside/offline", f"{args.rate:g}Hz p50 ms", f"{args.rate:g}Hz p99 ms", "skipped",
                        "p99/offline"], rows))
    if args.json:
        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    sys.exit(run())
